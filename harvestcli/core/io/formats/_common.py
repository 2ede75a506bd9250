"""Helpers shared by the label-format modules: categories, numbers, output names, image copies, image headers,
XML and text reading. Masks and polygons are in `masks`.
"""

from __future__ import annotations

import os
import re
import shutil
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from harvestcli.core.errors import InputError
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import CATEGORIES, Dataset, ImageEntry

# -- categories ---------------------------------------------------------------------------------------------------

class CategoryMap:
    """Label names ↔ category ids: the fixed ones (1 apple, 2 branch) first, unknown names appended (3, 4, ...)."""

    def __init__(self, categories: Iterable[Mapping[str, Any]] = CATEGORIES) -> None:
        self.categories: list[dict[str, Any]] = [dict(c) for c in categories]
        self._by_name = {str(c["name"]).lower(): int(c["id"]) for c in self.categories if "name" in c}

    def id_for(self, name: str) -> int:
        key = str(name).strip().lower()
        if key not in self._by_name:
            new_id = max((int(c["id"]) for c in self.categories), default=0) + 1
            self.categories.append({"id": new_id, "name": str(name).strip()})
            self._by_name[key] = new_id
        return self._by_name[key]


def category_names(ds: Dataset) -> dict[int, str]:
    """category id → name (a category without a name is called by its id)."""
    return {int(c["id"]): str(c.get("name", c["id"])) for c in ds.categories}


# -- numbers ------------------------------------------------------------------------------------------------------

def fmt_num(value: float, *, decimals: int = 6) -> str:
    """A number for a text format: '12' for integral values, otherwise up to `decimals` decimals, no trailing 0s."""
    v = float(value)
    r = round(v)
    if abs(v - r) < 0.5 * 10.0 ** -decimals:
        return str(int(r))
    return f"{v:.{decimals}f}".rstrip("0").rstrip(".")


# -- output names -------------------------------------------------------------------------------------------------

_SAFE_PART = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 ._+=,()-]*$")
_UNSAFE_CHARS = re.compile(r"[^A-Za-z0-9._+=,()-]+")


def safe_relpath(file_name: str) -> str:
    """A relative POSIX path for an image's copy: `file_name` itself when it is a clean relative path, else a
    file-safe name (recording keys `TOPIC@STAMP_NS` become `TOPIC_STAMP_NS` with separators made `_`)."""
    norm = file_name.replace("\\", "/")
    parts = PurePosixPath(norm).parts
    if norm.startswith("/") and "@" not in norm and Path(norm).suffix:
        # an absolute path to a real file: keep its base name
        base = _safe_base(parts[-1])
        if base != "image":
            return base
    clean = [p for p in parts if p not in ("", "/", ".", "..")]
    if clean and "@" not in norm and all(_SAFE_PART.match(p) for p in clean):
        return "/".join(clean)
    return _safe_base(file_name)


def _safe_base(name: str) -> str:
    """`name` with odd characters made `_`; never empty, never hidden: a name of only such characters
    (`苹果.jpg` -> `.jpg`) becomes `image.jpg`, a file every reader sees, with its suffix."""
    base = _UNSAFE_CHARS.sub("_", name).strip("_")
    return "image" + base if not base or base.startswith(".") else base


def output_names(ds: Dataset, *, strip_dir: str | None = None) -> dict[int, str]:
    """image id → relative output path, unique even when ignoring the suffix (label files are named by stem).
    `strip_dir` drops that leading folder (YOLO puts the images in `images/` itself: `images/x.jpg` stays
    `images/x.jpg`, not `images/images/x.jpg`)."""
    out: dict[int, str] = {}
    taken: set[str] = set()
    for im in ds.images:
        rel = safe_relpath(im.file_name)
        if strip_dir is not None and rel.startswith(strip_dir + "/"):
            rel = rel[len(strip_dir) + 1:]
        p = PurePosixPath(rel)
        stem_key = str(p.with_suffix("")).lower()
        n = 1
        while stem_key in taken:
            n += 1
            p = PurePosixPath(rel)
            p = p.with_name(f"{p.stem}_{n}{p.suffix}")
            stem_key = str(p.with_suffix("")).lower()
        taken.add(stem_key)
        out[im.id] = str(p)
    return out


def image_source_path(ds: Dataset, im: ImageEntry) -> Path:
    """Where an image's file is: `file_name` looked up the way every COCO reader does (`coco.resolve_image_file`:
    in the recorded `info.image_root`, then under the dataset's root and its `images/` folder, Windows `\\`
    separators also read as `/`), or absolute; the plain path when it is nowhere."""
    if ds.root is None and not ds.info:
        return Path(im.file_name)
    from harvestcli.core.io.formats.coco import resolve_image_file

    return resolve_image_file(ds.root, im.file_name, ds.info)


def is_recording_frame(im: ImageEntry) -> bool:
    """A frame of a recording (file_name = `TOPIC@STAMP_NS`, with its topic and stamp): it has no image file."""
    return "topic" in im.extra and "stamp_ns" in im.extra and "@" in im.file_name


def _missing_problem(ds: Dataset, missing: list[ImageEntry], total: int) -> str:
    """"images[i]: image file 'x.jpg' not found (N of M image files missing; looked in A, B, C)", or, for a
    recording's frames, how to get image files."""
    from harvestcli.core.io.formats.coco import image_search_dirs

    frames = [im for im in missing if is_recording_frame(im)]
    if frames:
        src = frames[0].extra.get("source")
        where = f" {src}" if isinstance(src, str) and src else " RECORDING"
        return (f"{len(frames)} of {total} images are frames of a recording (e.g. {frames[0].file_name!r}), not "
                f"image files: write them as images with `harvest extract{where} --out DIR` and use its images.json")
    dirs = image_search_dirs(ds.root, ds.info) if ds.root is not None or ds.info else [Path(".")]
    shown = ", ".join(str(d) for d in dirs[:3]) + (f" and {len(dirs) - 3} more" if len(dirs) > 3 else "")
    entry = next(f"images[{i}]" for i, im in enumerate(ds.images) if im is missing[0])
    return (f"{entry}: image file {missing[0].file_name!r} not found ({len(missing)} of {total} image files missing; "
            f"looked in {shown}); --images DIR says where they are")


def check_images_exist(ds: Dataset, *, label_file: object = None, sizes: bool = False,
                       progress: ProgressFn | None = None, allow_recording_frames: bool = False) -> list[ImageEntry]:
    """InputError naming the label file, how many image files are missing, the folders searched and an example;
    with `sizes`, also for the first image whose declared width x height is not the file's (read from the header).
    A recording's frames have no image file: with `allow_recording_frames` they are returned (for a writer that
    needs no pixels), otherwise the error says how to get image files. `progress` wraps the per-image loop (see
    `core.progress`)."""
    missing: list[ImageEntry] = []
    frames: list[ImageEntry] = []
    for i, im in enumerate(tracked(ds.images, progress=progress, stage="checking images")):
        src = image_source_path(ds, im)
        if not src.is_file():
            if allow_recording_frames and is_recording_frame(im):
                frames.append(im)
            else:
                missing.append(im)
            continue
        if sizes and not missing:
            real = image_sizes_wh(src)
            if (im.width, im.height) not in real:
                raise InputError(label_file if label_file is not None else ds.root,
                                 f"images[{i}] {im.file_name!r}: declared {im.width}x{im.height} but the file is "
                                 f"{real[0][0]}x{real[0][1]}")
    if missing:
        raise InputError(label_file if label_file is not None else ds.root,
                         _missing_problem(ds, missing, len(ds.images)))
    return frames


@dataclass
class SaveResult:
    """What a writer did: the main output path, counts, and anything the format could not carry."""

    path: Path
    format: str
    images: int = 0
    annotations: int = 0
    files: int = 0
    images_copied: int = 0
    images_linked: int = 0
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"path": str(self.path), "format": self.format, "images": self.images,
                "annotations": self.annotations, "files": self.files, "images_copied": self.images_copied,
                "images_linked": self.images_linked, "notes": list(self.notes)}


IMAGE_MODES = ("link", "copy", "none")


def place_image(src: Path, dst: Path, *, mode: str, result: SaveResult) -> None:
    """Hard-link (when possible, mode 'link') or copy `src` to `dst`; 'none' does nothing."""
    if mode == "none":
        return
    if mode not in IMAGE_MODES:
        raise ValueError(f"image mode must be one of {IMAGE_MODES}, got {mode!r}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        if dst.exists() and os.path.samefile(src, dst):
            result.images_linked += 1
            return
    except OSError:
        pass
    if mode == "link":
        tmp = dst.with_name(f".{dst.name}.link")
        try:
            tmp.unlink(missing_ok=True)
            os.link(src, tmp)
            os.replace(tmp, dst)
            result.images_linked += 1
            return
        except OSError:
            tmp.unlink(missing_ok=True)
    from harvestcli.core.atomic import atomic_path

    try:
        with atomic_path(dst) as tmp_path:
            shutil.copyfile(src, tmp_path)
    except FileNotFoundError:
        raise InputError(src, "image file not found") from None
    result.images_copied += 1


def place_images(ds: Dataset, *, out_dir: Path, names: Mapping[int, str], mode: str, result: SaveResult,
                 progress: ProgressFn | None = None) -> None:
    """Every image of `ds` to `out_dir / names[id]` (see `place_image`), after checking that all are there.
    `progress` wraps the per-image loop (see `core.progress`)."""
    if mode == "none":
        return
    frames = {im.id for im in check_images_exist(ds, allow_recording_frames=True)}
    if frames:
        result.notes.append(f"{len(frames)} images are frames of a recording, with no image file: labels written "
                            "without them (`harvest extract` writes the frames as images)")
    stage = "linking images" if mode == "link" else "copying images"
    for im in tracked(ds.images, progress=progress, stage=stage):
        if im.id not in frames:
            place_image(image_source_path(ds, im), out_dir / names[im.id], mode=mode, result=result)


def lost_notes(ds: Dataset, *, fmt: str, scores: bool, masks: bool, image_extra: bool = False,
               carried: Sequence[str] = ()) -> list[str]:
    """Plain statements of what `fmt` drops from `ds`."""
    notes = []
    if not scores:
        n = sum(a.score is not None for a in ds.annotations)
        if n:
            notes.append(f"{n} scores dropped ({fmt} has no score field)")
    if not masks:
        n = sum(a.rle is not None for a in ds.annotations)
        if n:
            notes.append(f"{n} masks dropped")
    n = sum(bool(a.iscrowd) for a in ds.annotations)
    if n:
        notes.append(f"iscrowd dropped on {n} annotations ({fmt} has no crowd flag)")
    keys = sorted({k for a in ds.annotations for k in a.extra if k != "area" and k not in carried})
    if keys:
        notes.append(f"annotation fields not carried by {fmt}: {', '.join(keys)}")
    if not image_extra:
        keys = sorted({k for im in ds.images for k in im.extra})
        if keys:
            notes.append(f"image fields not carried by {fmt}: {', '.join(keys)}")
    return notes


# -- image headers -----------------------------------------------------------------------------------------------------

def image_sizes_wh(path: Path) -> list[tuple[int, int]]:
    """The (width, height) an image may be taken to have, from its header: as stored, then (for a JPEG whose
    EXIF orientation turns it by 90 degrees) as displayed, which is what decoders that apply EXIF give. No pixels
    are decoded, so an image of any size has one (see `images.read_header`)."""
    from harvestcli.core.io.images import read_header

    return read_header(path).sizes_wh


def image_size_wh(path: Path) -> tuple[int, int]:
    """(width, height) from the image header, without decoding the pixels, as displayed (EXIF orientation
    applied): what harvest's decoders give (OpenCV applies EXIF), Ultralytics' exif_size and LabelMe's loader."""
    return image_sizes_wh(path)[-1]


# -- XML ----------------------------------------------------------------------------------------------------------

def parse_xml(text: str | bytes, *, source: object):
    """ElementTree root, InputError with line and column on malformed XML."""
    import xml.etree.ElementTree as ET

    try:
        return ET.fromstring(text)
    except ET.ParseError as err:
        line, col = err.position
        raise InputError(source, f"malformed XML at line {line} column {col + 1}: {str(err).split(':')[0]}") from None
