"""The frame loop `detect` and `segment` share: stream predictions into a resumable writer, draw overlays, log
Foxglove frames, and close or abort everything together; and the OpenMP wait policy they (and `run`) set before
torch loads."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harvestcli.commands._console import progress


@dataclass
class LoopResult:
    images: int  # frames predicted in this run
    skipped: int  # frames already in the writer (--resume)
    found: int  # instances in the new frames
    seconds: float
    counts: dict[str, Any]  # the writer's totals after finishing


def predict_frames(stream: Iterable[Any], *, writer, total: int | None, description: str, no_progress: bool,
                   info: dict[str, Any], overlay_dir: Path | None = None,
                   draw: Callable[[Any], Any] | None = None, mcap_out: Path | None = None,
                   log_frame: Callable[..., None] | None = None) -> LoopResult:
    """Each prediction (with `.frame.key`, `len()`) goes to `writer` unless already done; `draw(pred)` gives its
    overlay image; `log_frame(log, pred, index=i)` writes it to the Foxglove log at `mcap_out`."""
    log = None
    if mcap_out is not None:
        from harvestcli.core.io.writers.foxglove import FoxgloveMcapWriter  # noqa: PLC0415 - mcap only when asked

        log = FoxgloveMcapWriter(mcap_out)
    n_new = n_skipped = n_found = 0
    overlay_names = None
    t0 = time.perf_counter()
    try:
        for index, pred in enumerate(progress(stream, total=total, description=description, enabled=not no_progress,
                                              unit="images")):
            is_new = pred.frame.key not in writer.done
            if is_new:
                writer.add(pred)
                n_new += 1
                n_found += len(pred)
            else:
                n_skipped += 1
            if overlay_dir is not None and draw is not None:
                from harvestcli.core.names import FrameNames  # noqa: PLC0415
                from harvestcli.core.render import write_overlay  # noqa: PLC0415

                # every frame of the stream claims its name, done or not, so a resumed run names them as before
                overlay_names = overlay_names or FrameNames()
                path = overlay_dir / f"{overlay_names.stem(pred.frame.key)}.jpg"
                if is_new or not path.is_file():
                    write_overlay(path, draw(pred))
            if log is not None and log_frame is not None:
                log_frame(log, pred, index=index)
        elapsed = time.perf_counter() - t0
        counts = writer.finish(info=info)
        if log is not None:
            log.close()
    except BaseException:
        writer.close()
        if log is not None:
            log.abort()
        raise
    return LoopResult(images=n_new, skipped=n_skipped, found=n_found, seconds=elapsed, counts=counts)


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
