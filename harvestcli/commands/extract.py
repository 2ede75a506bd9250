"""`harvest extract SOURCE --out DIR`: frames as an image folder that re-reads as a source.

DIR/color/NAME.png (RGB), DIR/depth/NAME.png (uint16 millimetres, when the frame has depth), DIR/camera.yaml
(ROS camera_info of the first frame with intrinsics) and DIR/images.json (COCO: `file_name` is the colour
image's path relative to DIR; `key`, `source`, `topic`, `stamp_ns`, `frame_id` and `depth_file` say where
each frame came from). NAME is the frame key made file-safe (`TOPIC@STAMP_NS` → `TOPIC_STAMP_NS`).
"""

from __future__ import annotations

import re
from pathlib import Path, PurePosixPath
from typing import Any

import typer

from harvestcli.commands._console import print_json_line, progress, stdout_console
from harvestcli.commands._options import JsonFlag, NoProgress, OutDir, Overwrite, Resume, SourceArg, SourceParams
from harvestcli.commands._options import many_sources, source_params

app = typer.Typer()

_UNSAFE = re.compile(r"[^A-Za-z0-9._+=,()-]+")


def frame_file_stem(key: str) -> str:
    """A relative, file-safe path (no suffix) for a frame key: recording keys flattened, image keys keep folders."""
    if "@" in key:
        return _UNSAFE.sub("_", key).strip("_") or "frame"
    parts = [p for p in PurePosixPath(key.replace("\\", "/")).with_suffix("").parts if p not in ("/", ".", "..")]
    return "/".join(_UNSAFE.sub("_", p).strip("_") or "_" for p in parts) or "frame"


@app.command("extract")
@many_sources("extract")
@source_params()
def extract(
    source: SourceArg,
    out: OutDir,
    src: SourceParams,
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
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.paths import check_output_dir, claim_output_dir

    check_output_dir(out)  # a wrong-kind output fails now, not after reading the source
    check_output_dir(Path(out) / "color")
    out = claim_output_dir(out, "extract", resume=resume, overwrite=overwrite, resumable=True)
    summary = _extract(open_source(source, src.options(require_depth=require_depth)), out=out, resume=resume,
                       show_progress=not no_progress)
    if json_out:
        print_json_line(summary)
        return
    con = stdout_console()
    parts = ["color/"] + (["depth/"] if summary["with_depth"] else []) + \
        (["camera.yaml"] if summary["camera_yaml"] else []) + ["images.json"]
    skipped = f", {summary['skipped']} already there" if summary["skipped"] else ""
    con.print(f"{summary['frames']} frames ({summary['with_depth']} with depth{skipped}) → {out}: {', '.join(parts)}")
    if summary["unpaired"]:
        con.print(f"[yellow]note:[/yellow] {summary['unpaired']} frames had no depth within {src.max_dt * 1000:g} ms "
                  "(raise --max-dt, or --require-depth to fail instead)")


def _extract(src: Any, *, out: Path, resume: bool, show_progress: bool) -> dict[str, Any]:
    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.io.images import depth_to_mm_u16, write_image
    from harvestcli.core.io.intrinsics import save_camera_yaml
    from harvestcli.core.records import Dataset, ImageEntry

    out.mkdir(parents=True, exist_ok=True)
    images: list[ImageEntry] = []
    taken: set[str] = set()
    camera = None
    written = skipped = with_depth = 0
    for frame in progress(src.frames(), total=src.count_hint(), description="extract", enabled=show_progress):
        stem = frame_file_stem(frame.key)
        name, n = stem, 1
        while name.lower() in taken:
            n += 1
            name = f"{stem}_{n}"
        taken.add(name.lower())
        color_rel = f"color/{name}.png"
        depth_rel = f"depth/{name}.png" if frame.depth is not None else None
        done = (out / color_rel).is_file() and (depth_rel is None or (out / depth_rel).is_file())
        if resume and done:
            skipped += 1
        else:
            write_image(out / color_rel, frame.color)
            if depth_rel is not None:
                write_image(out / depth_rel, depth_to_mm_u16(frame.depth))
            written += 1
        with_depth += depth_rel is not None
        if camera is None and frame.intrinsics is not None:
            camera = frame.intrinsics
        extra: dict[str, Any] = {"key": frame.key, "source": frame.source, "stamp_ns": frame.stamp_ns}
        if frame.topic:
            extra["topic"] = frame.topic
        if frame.frame_id:
            extra["frame_id"] = frame.frame_id
        if depth_rel is not None:
            extra["depth_file"] = depth_rel
        images.append(ImageEntry(id=len(images) + 1, file_name=color_rel, width=frame.width, height=frame.height,
                                 extra=extra))
    if not images:
        from harvestcli.core.errors import InputError

        raise InputError(src.path, "no frames in the selection (check --start/--end/--every/--limit and the topics)")
    if camera is not None:
        save_camera_yaml(out / "camera.yaml", camera)
    save_coco(out / "images.json", Dataset(images=images, annotations=[], root=out))
    return {
        "out": str(out),
        "frames": len(images),
        "written": written,
        "skipped": skipped,
        "with_depth": with_depth,
        "unpaired": int(getattr(src, "unpaired", 0) or 0),
        "camera_yaml": camera is not None,
        "images_json": str(out / "images.json"),
    }
