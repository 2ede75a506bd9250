"""`harvest extract SOURCE --out DIR`: frames as an image folder that re-reads as a source.

DIR/color/NAME.png (RGB), DIR/depth/NAME.png (uint16 millimetres, when the frame has depth), DIR/camera.yaml
(ROS camera_info of the first frame with intrinsics) and DIR/images.json (COCO: `file_name` is the colour
image's path relative to DIR; `key`, `source`, `topic`, `stamp_ns`, `frame_id` and `depth_file` say where
each frame came from). NAME is the frame key made file-safe (`TOPIC@STAMP_NS` → `TOPIC_STAMP_NS`). The writing
is core/io/extract.py.
"""

from __future__ import annotations

from pathlib import Path

import typer

from harvestcli.commands._console import print_json_line, progress_fn, stdout_console
from harvestcli.commands._options import (
    JsonFlag,
    NoProgress,
    OutDir,
    Overwrite,
    Resume,
    SourceArg,
    SourceParams,
    many_sources,
    source_params,
)

app = typer.Typer()


@app.command("extract")
@many_sources("extract", window_merge="harvestcli.core.io.extract:merge_windows")
@source_params()
def extract(
    source: SourceArg,
    out: OutDir,
    src_params: SourceParams,
    require_depth: bool = typer.Option(False, "--require-depth", help="Fail when a colour frame has no depth."),
    resume: Resume = False,
    overwrite: Overwrite = False,
    no_progress: NoProgress = False,
    json_out: JsonFlag = False,
) -> None:
    """Write the frames of SOURCE as an image folder: color/ (PNG), depth/ (uint16 mm PNG), camera.yaml and a
    COCO images.json listing every frame with its key, topic and stamp.

    Example: harvest extract recording.bag --out frames/ --every 5
    """
    from harvestcli.core.io.extract import extract_frames
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.paths import check_output_dir, claim_output_dir

    check_output_dir(out)  # a wrong-kind output fails now, not after reading the source
    check_output_dir(Path(out) / "color")
    out = claim_output_dir(out, "extract", resume=resume, overwrite=overwrite, resumable=True)
    src = open_source(source, src_params.options(require_depth=require_depth))
    summary = extract_frames(src, out=out, resume=resume, progress=progress_fn("extract", enabled=not no_progress))
    if json_out:
        print_json_line(summary.as_dict())
        return
    con = stdout_console()
    parts = ["color/"] + (["depth/"] if summary.with_depth else []) + \
        (["camera.yaml"] if summary.camera_yaml else []) + ["images.json"]
    skipped = f", {summary.skipped} already there" if summary.skipped else ""
    con.print(f"{summary.frames} frames ({summary.with_depth} with depth{skipped}) → {out}: {', '.join(parts)}")
    if summary.unpaired:
        con.print(f"[yellow]note:[/yellow] {summary.unpaired} frames had no depth within "
                  f"{src_params.max_dt * 1000:g} ms (raise --max-dt, or --require-depth to fail instead)")
