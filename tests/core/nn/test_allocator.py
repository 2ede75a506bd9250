import platform

import numpy as np
import pytest

from harvestcli.core.nn import allocator


@pytest.fixture
def fresh(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    for v in (*allocator._ENV_VARS, "GLIBC_TUNABLES", "LD_PRELOAD"):
        monkeypatch.delenv(v, raising=False)
    return allocator


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's mallopt")
def test_retain_freed_memory_applies_once_and_memory_still_works(fresh):
    assert fresh.retain_freed_memory() is True
    assert fresh.retain_freed_memory() is True  # idempotent: the answer of the first call
    big = np.ones((8, 1024, 1024), np.float32)  # 32 MiB allocated and freed under the raised thresholds
    assert float(big.sum()) == 8 * 1024 * 1024
    del big


@pytest.mark.parametrize("var, value", [("MALLOC_TRIM_THRESHOLD_", "131072"),
                                        ("GLIBC_TUNABLES", "glibc.malloc.trim_threshold=131072"),
                                        ("LD_PRELOAD", "/usr/lib/libjemalloc.so.2")])
def test_a_user_tuned_malloc_is_left_alone(fresh, monkeypatch, var, value):
    monkeypatch.setenv(var, value)
    assert fresh.retain_freed_memory() is False
