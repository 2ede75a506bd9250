"""What `detect` and `segment` share on the command side: the progress display they hand to their core run (the
frame loop itself is `core.detect.loop.predict_frames`), and the OpenMP wait policy they (and `run`) set before
torch loads."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from harvestcli.commands._console import progress
from harvestcli.core.progress import ProgressFn


def images_progress(*, enabled: bool = True) -> ProgressFn:
    """The `ProgressFn` detect and segment hand to their core run: a progress display counting images, titled by
    the loop's stage."""

    def shown(items: Iterable[Any], total: int | None, stage: str) -> Iterable[Any]:
        return progress(items, total=total, description=stage, enabled=enabled, unit="images")

    return shown


def prefer_passive_openmp() -> str:
    """Make OpenMP threads sleep, not spin, while they wait (unless OMP_WAIT_POLICY is set already); returns the
    policy in force. Must run before torch is imported to take effect.

    On a machine whose cores other processes also use (a shared 2-core box, a robot computer running ROS nodes)
    spinning threads steal the cores their team-mates need: a 2-thread LW-net forward pass measured 2-5 s instead
    of 0.08 s with the passive policy under a load of 10 (benchmarks/detect_bench.py --omp-wait compares both).
    """
    import os
    import sys

    if "torch" in sys.modules:
        return os.environ.get("OMP_WAIT_POLICY", "default (torch already loaded)")
    return os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
