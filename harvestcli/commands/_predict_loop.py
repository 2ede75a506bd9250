"""What `detect` and `segment` share on the command side: claiming their outputs, the progress display they hand to
their core run (the frame loop itself is `core.detect.loop.predict_frames`), the summary they render, and the
OpenMP wait policy they (and `run`) set before torch loads."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

from harvestcli.commands._console import print_json_line, progress, stdout_console
from harvestcli.commands._options import MAX_IMGSZ, ValFlag, finite, option_group, positive, stride32
from harvestcli.core.progress import ProgressFn

if TYPE_CHECKING:
    from harvestcli.commands._options import SourceParams
    from harvestcli.core.detect.run import PredictSummary


# the network options detect and segment share (their help names what they find: boxes or apples)
Iou = Annotated[float, typer.Option("--iou", max=1.0, callback=positive, help="NMS IoU threshold.")]
ImgSz = Annotated[Optional[int], typer.Option("--imgsz", min=32, max=MAX_IMGSZ, callback=stride32, help="Network input's longer side, a multiple of 32 (default: the checkpoint's validation size, else 640).")]
Batch = Annotated[int, typer.Option("--batch", min=1, max=1024, help="Frames per forward pass.")]


def weights_option(help: str):
    return Annotated[Optional[Path], typer.Option("--weights", "-w", help=help)]


def conf_option(found: str):
    return Annotated[Optional[float], typer.Option("--conf", min=0.0, max=1.0, callback=finite, show_default=False, help=f"Keep {found} scoring at least this [default: 0.5; 0.001 with --val].")]


def max_det_option(found: str):
    return Annotated[Optional[int], typer.Option("--max-det", min=1, max=100000, show_default=False, help=f"At most this many {found} per frame [default: 300].")]


@dataclass(frozen=True)
class NetworkParams:
    """The network options detect and segment share, as given (--weights --conf --iou --imgsz --batch --max-det
    --val); a command takes them as one parameter through `network_params`."""

    weights: Path | None = None
    conf: float | None = None
    iou: float = 0.45
    imgsz: int | None = None
    batch: int = 4
    max_det: int | None = None
    val: bool = False


def network_params(*, weights_help: str, found: str):
    """The `NetworkParams` block for a command; `found` names what it finds (boxes, apples) in the help."""
    options = {"weights": weights_option(weights_help), "conf": conf_option(found), "iou": Iou, "imgsz": ImgSz,
               "batch": Batch, "max_det": max_det_option(found), "val": ValFlag}
    return option_group(NetworkParams, options)


def claim_outputs(out: Path, command: str, *, subdirs: Sequence[str], resume: bool, overwrite: bool,
                  mcap_out: Path | None) -> Path:
    """Check DIR and its `subdirs` (a wrong-kind output fails now, not after the whole run), claim DIR and
    --mcap-out (resumable); returns DIR as claimed."""
    from harvestcli.core.paths import check_output_dir, claim_output_dir, claim_output_file

    check_output_dir(out)
    for sub in subdirs:
        check_output_dir(out / sub)
    out = claim_output_dir(out, command, resume=resume, overwrite=overwrite, resumable=True)
    if mcap_out is not None:
        claim_output_file(mcap_out, resume=resume, overwrite=overwrite, resumable=True, option="--mcap-out")
    return out


def source_args(params: SourceParams) -> dict[str, Any]:
    """The SOURCE options detect and segment take, as args.yaml records them."""
    return {"color_topic": params.color_topic, "recursive": params.recursive, "every": params.every,
            "start": params.start, "end": params.end, "limit": params.limit}


def images_progress(*, enabled: bool = True) -> ProgressFn:
    """The `ProgressFn` detect and segment hand to their core run: a progress display counting images, titled by
    the loop's stage."""

    def shown(items: Iterable[Any], total: int | None, stage: str) -> Iterable[Any]:
        return progress(items, total=total, description=stage, enabled=enabled, unit="images")

    return shown


def render_summary(summary: PredictSummary, *, verb: str, json_out: bool) -> None:
    """The --json line, or the lines saying what the run found and where it went."""
    if json_out:
        print_json_line(summary.as_dict())
        return
    rate = f" ({summary.images_per_s} images/s)" if summary.images_per_s else ""
    skipped = f", {summary.skipped} already done" if summary.skipped else ""
    semantic = f", semantic masks → {summary.semantic_dir}" if summary.semantic_dir is not None else ""
    con = stdout_console()
    con.print(f"{verb} {summary.annotations} apples in {summary.images} images{skipped}{rate} → "
              f"{summary.predictions}{semantic}")
    if summary.overlays is not None:
        con.print(f"overlays → {summary.overlays}")
    if summary.mcap is not None:
        con.print(f"Foxglove MCAP → {summary.mcap}")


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
