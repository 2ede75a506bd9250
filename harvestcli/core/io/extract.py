"""`harvest extract`'s run: the frames of a SOURCE written as an image folder that re-reads as a source.

OUT/color/NAME.png (RGB), OUT/depth/NAME.png (uint16 millimetres, when the frame has depth), OUT/camera.yaml
(ROS camera_info of the first frame with intrinsics) and OUT/images.json (COCO: `file_name` is the colour
image's path relative to OUT; `key`, `source`, `topic`, `stamp_ns`, `frame_id` and `depth_file` say where
each frame came from). NAME is the frame key made file-safe (`frame_file_stem`).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from harvestcli.core.progress import ProgressFn

_UNSAFE = re.compile(r"[^A-Za-z0-9._+=,()-]+")


def frame_file_stem(key: str) -> str:
    """A relative, file-safe path (no suffix) for a frame key: recording keys flattened, image keys keep folders."""
    if "@" in key:
        return _UNSAFE.sub("_", key).strip("_") or "frame"
    parts = [p for p in PurePosixPath(key.replace("\\", "/")).with_suffix("").parts if p not in ("/", ".", "..")]
    return "/".join(_UNSAFE.sub("_", p).strip("_") or "_" for p in parts) or "frame"


def unique_name(stem: str, taken: set[str]) -> str:
    """`stem`, or `stem_2`, `stem_3` ... where an earlier frame took it (case-insensitively: two keys that differ
    in case only would share a file on macOS and Windows); adds the name to `taken`."""
    name, n = stem, 1
    while name.lower() in taken:
        n += 1
        name = f"{stem}_{n}"
    taken.add(name.lower())
    return name


@dataclass(frozen=True)
class ExtractSummary:
    """What `extract_frames` wrote; `as_dict()` is the command's `--json` summary, key for key."""

    out: str
    frames: int
    written: int
    skipped: int  # already there (--resume)
    with_depth: int
    unpaired: int  # colour frames that found no depth within --max-dt
    camera_yaml: bool
    images_json: str

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def extract_frames(src: Any, *, out: Path, resume: bool = False, progress: ProgressFn | None = None) -> ExtractSummary:
    """Write the frames of the opened source `src` into `out` (claimed by the command); with `resume`, frames
    whose files are there are not written again. `progress` wraps the frame loop (stage 'extract')."""
    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.io.images import depth_to_mm_u16, write_image
    from harvestcli.core.io.intrinsics import save_camera_yaml
    from harvestcli.core.records import Dataset, ImageEntry

    out.mkdir(parents=True, exist_ok=True)
    images: list[ImageEntry] = []
    taken: set[str] = set()
    camera = None
    written = skipped = with_depth = 0
    frames = src.frames()
    if progress is not None:
        frames = progress(frames, src.count_hint(), "extract")
    for frame in frames:
        name = unique_name(frame_file_stem(frame.key), taken)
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
    return ExtractSummary(out=str(out), frames=len(images), written=written, skipped=skipped, with_depth=with_depth,
                          unpaired=int(getattr(src, "unpaired", 0) or 0), camera_yaml=camera is not None,
                          images_json=str(out / "images.json"))


def merge_windows(*, parts: list[Path], out: Path, replace: dict[str, Any]) -> dict[str, int]:
    """--window (core/many_windows.py): the folders `parts` that windows of one recording were extracted into
    (in frame order) joined into `out` as one whole-source run writes it: the frames' files moved (renamed by
    the whole run's naming rule, which only a stem taken twice changes; hard links where the file system has them), images.json numbered afresh and written
    once, the first window's camera.yaml (the whole run's first frame with intrinsics). `replace` is unused:
    extract writes no args.yaml."""
    import shutil

    from harvestcli.core.atomic import link_or_copy
    from harvestcli.core.errors import InputError
    from harvestcli.core.io.formats.coco import load_coco, save_coco
    from harvestcli.core.records import Dataset, ImageEntry

    if not parts:
        raise InputError(out, "no windows to merge")
    out.mkdir(parents=True, exist_ok=True)
    images: list[ImageEntry] = []
    taken: set[str] = set()
    camera: Path | None = None
    moves: list[tuple[Path, Path]] = []
    for part in parts:
        path = part / "images.json"
        try:
            ds = load_coco(path)
        except Exception as err:  # noqa: BLE001 - any unreadable part is the same bad input
            raise InputError(path, f"a window's images.json cannot be read ({err})") from None
        if camera is None and (part / "camera.yaml").is_file():
            camera = part / "camera.yaml"
        for im in ds.images:
            extra = dict(im.extra)
            name = unique_name(frame_file_stem(str(extra.get("key", im.file_name))), taken)
            color_rel = f"color/{name}.png"
            moves.append((part / im.file_name, out / color_rel))
            if extra.get("depth_file"):
                moves.append((part / str(extra["depth_file"]), out / f"depth/{name}.png"))
                extra["depth_file"] = f"depth/{name}.png"
            images.append(ImageEntry(id=len(images) + 1, file_name=color_rel, width=im.width, height=im.height,
                                     extra=extra))
    for src, _ in moves:
        if not src.is_file():
            raise InputError(src, "a window's frame file is missing")
    for src, dst in moves:  # linked, not moved: a merge cut off half-way starts again from intact parts
        dst.parent.mkdir(parents=True, exist_ok=True)
        link_or_copy(src, dst)
    if camera is not None:
        shutil.copyfile(camera, out / "camera.yaml")
    save_coco(out / "images.json", Dataset(images=images, annotations=[], root=out))
    return {"images": len(images), "frames": len(images)}
