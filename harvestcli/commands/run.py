"""`harvest run SOURCE --robot robot.yaml --out DIR`: segment → model-fruits → build-octree → plan on every frame,
with a self-contained HTML report."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import (
    MAX_IMGSZ,
    Device,
    JsonFlag,
    NoProgress,
    OutDir,
    Overwrite,
    Resume,
    SourceArg,
    SourceParams,
    finite,
    many_sources,
    positive,
    source_options,
    source_params,
    stride32,
)

if TYPE_CHECKING:
    from harvestcli.core.detect import PredictConfig
    from harvestcli.core.pipeline.summary import RunSummary
    from harvestcli.core.segment import Segmenter

app = typer.Typer()


@app.command("run")
@many_sources("run")
@source_params()
def run(
    source: SourceArg,
    robot: Annotated[Path, typer.Option("--robot", help="robot.yaml: camera mounting, flange pose per frame (or "
                                                        "tf_topic), arm, home joints, workspace.", show_default=False)],
    out: OutDir,
    weights: Annotated[Optional[Path], typer.Option("--weights", "-w", help="A DaSNet checkpoint (default: the bundled DaSNet-v2(LW-net)).")] = None,
    conf: Annotated[float, typer.Option("--conf", min=0.0, max=1.0, callback=finite, help="Keep (and model) apples scoring at least this.")] = 0.5,
    iou: Annotated[float, typer.Option("--iou", max=1.0, callback=positive, help="NMS IoU threshold.")] = 0.45,
    imgsz: Annotated[Optional[int], typer.Option("--imgsz", min=32, max=MAX_IMGSZ, callback=stride32, help="Network input's longer side, a multiple of 32 (default: the checkpoint's validation size, else 640).")] = None,
    method: Annotated[str, typer.Option("--method", help="Fruit centres: hough (3D sphere Hough), ransac or lsq.")] = "hough",
    voxel: Annotated[float, typer.Option("--voxel", min=0.001, max=10.0, callback=finite, help="Octree leaf voxel edge in metres.")] = 0.05,
    clearance: Annotated[float, typer.Option("--clearance", min=0.0, callback=finite, help="Octree: remove voxels within this many metres of a fruit's surface.")] = 0.10,
    fuse: Annotated[bool, typer.Option("--fuse", help="One scene seen by a moving camera: fuse all frames into one base-frame octree and plan every fruit against it (default: one octree per frame, each frame's fruits planned against its own obstacles).")] = False,
    device: Device = "auto",
    half: Annotated[bool, typer.Option("--half", help="bf16 autocast on CPU (fp16 on CUDA).")] = False,
    resume: Resume = False,
    overwrite: Overwrite = False,
    src_params: SourceParams = SourceParams(),
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Run the whole vision pipeline on an RGB-D SOURCE, one frame at a time: segment (DaSNet) → model-fruits
    (sphere Hough) → build-octree → plan (UR5), writing DIR/predictions.json + semantic/, fruits.json, octree/,
    plan.json, summary.json and report.html (one self-contained page: overlays, fruit tables, timings, plan).

    Example:

        harvest run samples/synth/color --depth-dir samples/synth/depth --intrinsics samples/synth/camera.yaml
        --robot samples/robot.yaml --out runs/synth

        harvest run samples/synth_ros2/recording --robot samples/synth_ros2/robot.yaml --out runs/ros2
    """
    summary = run_command(source=source, robot=robot, out=out, weights=weights, conf=conf, iou=iou, imgsz=imgsz,
                          method=method, voxel=voxel, clearance=clearance, fuse=fuse, device=device, half=half,
                          resume=resume, overwrite=overwrite, no_progress=no_progress,
                          options=dataclasses.asdict(src_params))
    if json_out:
        print_json_line(json_summary(summary))
        return
    print_summary(summary)


def run_command(*, source: Path, robot: Path, out: Path, weights: Path | None, conf: float = 0.5, iou: float = 0.45,
                imgsz: int | None = None, method: str = "hough", voxel: float = 0.05, clearance: float = 0.10,
                fuse: bool = False, device: str = "auto", half: bool = False, resume: bool = False,
                overwrite: bool = False, resumable: bool = True, no_progress: bool = False,
                options: dict[str, Any] | None = None) -> RunSummary:
    """Parse the settings into the core's configs and run the pipeline (shared with `harvest demo`)."""
    from harvestcli.core.paths import claim_output_dir

    # a wrong-kind output, or one holding an earlier run, fails now, not after the first stage
    claim_output_dir(out, "run", resume=resume, overwrite=overwrite, resumable=resumable)
    from harvestcli.commands._predict_loop import prefer_passive_openmp

    prefer_passive_openmp()  # before torch loads: a shared CPU's cores are not spun away
    from harvestcli.core.nn.allocator import retain_freed_memory

    retain_freed_memory()  # frame after frame the same buffers: keep them mapped
    from harvestcli.core.detect import PredictConfig
    from harvestcli.core.fruits import FruitConfig
    from harvestcli.core.octree.workspace import WorkspaceConfig
    from harvestcli.core.pipeline.run import RunConfig, run_pipeline

    weights = resolve_weights(weights)
    config = RunConfig(predict=PredictConfig(conf_thr=conf, iou_thr=iou, imgsz=imgsz, half=half, device=device),
                       fruits=FruitConfig(method=method), workspace=WorkspaceConfig(voxel_m=voxel, clearance_m=clearance),
                       fuse=fuse)
    opts = source_options(**(options or {}), require_depth=True)
    args = {"command": "run", "source": str(source), "robot": str(robot), "out": str(out), "weights": str(weights),
            "conf": conf, "iou": iou, "imgsz": imgsz, "method": method, "voxel": voxel, "clearance": clearance,
            "fuse": fuse, "device": device, "half": half, "resume": resume,
            **{k: (str(v) if isinstance(v, Path) else v) for k, v in (options or {}).items()}}

    wrap = progress_fn("run", enabled=not no_progress)
    return run_pipeline(source, out_dir=out, segmenter=segmenter_loader(weights, config.predict), robot_path=robot,
                        config=config, source_options=opts, resume=resume, progress=wrap, args=args)


def resolve_weights(weights: Path | None) -> Path:
    """The checkpoint to load: `weights`, else the bundled default (InputError when that is not installed)."""
    from harvestcli.commands.segment import default_weights
    from harvestcli.core.errors import InputError

    if weights is None:
        weights = default_weights()
        if not weights.is_file():
            raise InputError(weights, "the bundled default segmenter is not installed; pass --weights W "
                             "(a checkpoint from `harvest train --model dasnet-v2`)")
    return weights


def segmenter_loader(weights: Path, predict: PredictConfig) -> Callable[[], Segmenter]:
    """What loads the segmenter for the pipeline, which calls it once SOURCE and robot.yaml have passed their
    checks. A many-source run loads it once for all its sources (`core.many.shared`)."""

    def load():
        from harvestcli.core.many import shared
        from harvestcli.core.segment import Segmenter

        return shared(("segment", str(weights), repr(predict)), lambda: Segmenter.load(weights, config=predict))

    return load


def json_summary(summary: RunSummary) -> dict[str, Any]:
    """The one-line JSON: everything but the per-frame list (that is in DIR/summary.json)."""
    out = {k: v for k, v in summary.as_dict().items() if k not in ("frames", "settings")}
    out["report"] = str(Path(summary.out) / summary.files["report"])
    return out


def print_summary(summary: RunSummary) -> None:
    from rich.table import Table

    con = stdout_console()
    c, t, p = summary.counts, summary.timings, summary.plan
    resumed = f" ({c.resumed} resumed)" if c.resumed else ""
    con.print(f"{c.frames} frames{resumed}: {c.apples} apples segmented, {c.fruits_ok} fruits modelled "
              f"({c.fruits_rejected} rejected), {c.obstacles} obstacle boxes, {p['planned']} of {p['fruits']} "
              f"picks planned")
    table = Table(show_edge=False, header_style="bold", title="time per stage")
    for col in ("stage", "total s", "ms / frame"):
        table.add_column(col, justify="left" if col == "stage" else "right")
    for name, v in t.stages.items():
        table.add_row(name, f"{v.total_s:.3f}", f"{v.mean_ms:.1f}")
    con.print(table)
    reasons = ", ".join(f"{k} {v}" for k, v in p["by_reason"].items()) or "none"
    con.print(f"plan: skipped {reasons}; {p['approach_from_cone']} approaches from the cone")
    out = Path(summary.out)
    con.print(f"outputs → {out} (predictions.json, fruits.json, octree/, plan.json, summary.json)")
    con.print(f"report → {out / summary.files['report']}")
