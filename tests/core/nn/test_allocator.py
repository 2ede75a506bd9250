import sys

import numpy as np
import pytest

from harvestcli.core.nn import allocator


@pytest.fixture
def fresh(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    for v in allocator._ENV_VARS:
        monkeypatch.delenv(v, raising=False)
    return allocator


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_retain_freed_memory_applies_once_and_memory_still_works(fresh):
    assert fresh.retain_freed_memory() is True
    assert fresh.retain_freed_memory() is True  # idempotent: the answer of the first call
    big = np.ones((8, 1024, 1024), np.float32)  # 32 MiB allocated and freed under the raised thresholds
    assert float(big.sum()) == 8 * 1024 * 1024
    del big


def test_a_user_tuned_malloc_is_left_alone(fresh, monkeypatch):
    monkeypatch.setenv("MALLOC_TRIM_THRESHOLD_", "131072")
    assert fresh.retain_freed_memory() is False
