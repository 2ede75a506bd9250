"""Option types shared by commands, so every command spells SOURCE options the same way."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer

SOURCE_PANEL = "Source"


def number_check(*, above: float | None = None, multiple_of: int | None = None):
    """A typer `callback=` for number options, the one check every float option carries: NaN and ±inf are
    refused (typer's own min=/max= let NaN through where no bound is set, and ±inf past one side), and so is a
    value not strictly `above` (typer's bounds are inclusive) or not a `multiple_of` (the network's stride).
    Refusals read as typer's own: "Invalid value for '--x': ...", exit 2, before the command runs."""

    def check(value):
        if value is None:
            return value
        if isinstance(value, float) and not math.isfinite(value):
            raise typer.BadParameter("Input should be a finite number")
        if above is not None and not value > above:
            raise typer.BadParameter(f"Input should be greater than {above:g}")
        if multiple_of is not None and value % multiple_of:
            raise typer.BadParameter(f"Input should be a multiple of {multiple_of}")
        return value

    return check


finite = number_check()  # every float option: callback=finite, or one of these
positive = number_check(above=0)
stride32 = number_check(multiple_of=32)  # network input sizes (with min=32, max=MAX_IMGSZ)
MAX_IMGSZ = 4096
MAX_SEED = 2**32 - 1
MAX_WORKERS = 256

SourceArg = Annotated[
    Path,
    typer.Argument(
        help="Image file or folder, COCO .json, ROS1 .bag, ROS2 bag (folder/.db3/.mcap) or MCAP log.",
        show_default=False,
    ),
]
ColorTopic = Annotated[Optional[str], typer.Option("--color-topic", help="Colour image topic (default: the only one).", rich_help_panel=SOURCE_PANEL)]
DepthTopic = Annotated[Optional[str], typer.Option("--depth-topic", help="Depth image topic (default: the only one).", rich_help_panel=SOURCE_PANEL)]
InfoTopic = Annotated[Optional[str], typer.Option("--info-topic", help="CameraInfo topic (default: the one beside the image topic).", rich_help_panel=SOURCE_PANEL)]
MaxDt = Annotated[float, typer.Option("--max-dt", min=0.0, callback=finite, help="Pair depth with colour within this many seconds.", rich_help_panel=SOURCE_PANEL)]
DepthDir = Annotated[Optional[Path], typer.Option("--depth-dir", help="Folder of depth images named like the colour images (uint16 mm PNG or .npy metres).", rich_help_panel=SOURCE_PANEL)]
IntrinsicsFile = Annotated[Optional[Path], typer.Option("--intrinsics", help="ROS camera_info YAML or JSON {fx, fy, cx, cy, width, height}.", rich_help_panel=SOURCE_PANEL)]
ExtrinsicsFile = Annotated[Optional[Path], typer.Option("--extrinsics", help="YAML/JSON with T_color_depth (4x4, or {xyz, quat_xyzw}): registers a recording's depth camera into its colour camera when the recording holds no extrinsics (RealSense tf topics, /tf_static).", rich_help_panel=SOURCE_PANEL)]
DepthScale = Annotated[float, typer.Option("--depth-scale", callback=positive, help="Metres per unit of a uint16 depth PNG.", rich_help_panel=SOURCE_PANEL)]
Recursive = Annotated[bool, typer.Option("--recursive", help="Search image folders recursively (leaving out --depth-dir, and the depth/ and semantic/ folders beside a color/ folder).", rich_help_panel=SOURCE_PANEL)]
Every = Annotated[int, typer.Option("--every", min=1, help="Take every N-th frame.", rich_help_panel=SOURCE_PANEL)]
Start = Annotated[Optional[float], typer.Option("--start", min=0.0, callback=finite, help="Skip frames before S seconds from the recording's start.", rich_help_panel=SOURCE_PANEL)]
End = Annotated[Optional[float], typer.Option("--end", min=0.0, callback=finite, help="Stop at S seconds from the recording's start.", rich_help_panel=SOURCE_PANEL)]
Limit = Annotated[Optional[int], typer.Option("--limit", min=0, help="Read at most N frames.", rich_help_panel=SOURCE_PANEL)]

JsonFlag = Annotated[bool, typer.Option("--json", help="Print a one-line JSON summary as the last line on stdout.")]
NoProgress = Annotated[bool, typer.Option("--no-progress", help="No progress display.")]
OutDir = Annotated[Path, typer.Option("--out", "-o", help="Output folder.", show_default=False)]
Resume = Annotated[bool, typer.Option("--resume", help="Skip frames already in the output.")]
Overwrite = Annotated[bool, typer.Option("--overwrite", help="Replace the results already in the output (without it, the command refuses to).")]
Device = Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")]

CONF_DEFAULT, MAX_DET_DEFAULT = 0.5, 300  # detect/segment
VAL_CONF, VAL_MAX_DET = 0.001, 300  # --val: what Ultralytics' `val` keeps, so evaluate sees the whole PR curve
ValFlag = Annotated[bool, typer.Option("--val", help=f"Keep low-scoring predictions too, for `harvest evaluate` "
                                       f"(AP, PR curve): --conf {VAL_CONF:g} --max-det {VAL_MAX_DET}, as Ultralytics' "
                                       "val does; an explicit --conf or --max-det still wins.")]


def conf_and_max_det(conf: float | None, max_det: int | None, *, val: bool) -> tuple[float, int]:
    """detect/segment's --conf and --max-det: as given, else the --val values with --val, else the defaults."""
    if conf is None:
        conf = VAL_CONF if val else CONF_DEFAULT
    if max_det is None:
        max_det = VAL_MAX_DET if val else MAX_DET_DEFAULT
    return conf, max_det


def source_options(
    *,
    color_topic: str | None = None,
    depth_topic: str | None = None,
    info_topic: str | None = None,
    max_dt: float = 0.02,
    depth_dir: Path | None = None,
    intrinsics: Path | None = None,
    extrinsics: Path | None = None,
    depth_scale: float = 0.001,
    recursive: bool = False,
    every: int = 1,
    start: float | None = None,
    end: float | None = None,
    limit: int | None = None,
    require_depth: bool = False,
):
    """Build the core SourceOptions from the shared CLI options."""
    from harvestcli.core.io.sources import SourceOptions

    return SourceOptions(
        color_topic=color_topic, depth_topic=depth_topic, info_topic=info_topic, max_dt_s=max_dt,
        depth_dir=depth_dir, intrinsics_path=intrinsics, extrinsics_path=extrinsics, depth_scale=depth_scale, recursive=recursive,
        every=every, start_s=start, end_s=end, limit=limit, require_depth=require_depth,
    )
