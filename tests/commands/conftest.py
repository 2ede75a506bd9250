"""Shared by the many-recordings tests (test_many_sources, test_many_ray, test_many_windows): one local Ray per
module, and the comparisons of output folders."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray on 2 CPUs for the module (starting one costs seconds); skips where the `cluster` extra is not
    installed."""
    ray = pytest.importorskip("ray")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    yield ray
    ray.shutdown()


def tree(root: Path) -> dict[str, bytes]:
    """Every file under `root` (relative path -> bytes)."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def units(out: Path) -> list[dict]:
    """The manifest's units without their seconds (what two engines must agree on)."""
    return [{k: v for k, v in u.items() if k != "seconds"}
            for u in json.loads((out / "manifest.json").read_text())["units"]]
