"""Helpers shared by the label-format modules: categories, numbers, output names, image copies, masks.

Polygons here follow the continuous pixel convention of COCO: pixel (row r, column c) covers the square
[c, c+1) x [r, r+1), so its centre is (c + 0.5, r + 0.5). `polygon_from_mask` traces the pixel *edges* of a
mask and `mask_from_polygons` samples pixel centres with the even-odd rule, which makes the pair exact:
`mask_from_polygons(polygon_from_mask(m)) == m` for every mask, holes and several pieces included.
"""

from __future__ import annotations

import io
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import CATEGORIES, Annotation, Dataset, ImageEntry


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
        base = _UNSAFE_CHARS.sub("_", parts[-1]).strip("_")
        if base:
            return base
    clean = [p for p in parts if p not in ("", "/", ".", "..")]
    if clean and "@" not in norm and all(_SAFE_PART.match(p) for p in clean):
        return "/".join(clean)
    return _UNSAFE_CHARS.sub("_", file_name).strip("_") or "image"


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


# -- masks --------------------------------------------------------------------------------------------------------

def mask_of(ann: Annotation) -> np.ndarray | None:
    if ann.rle is None:
        return None
    from harvestcli.core.io.formats.coco import mask_from_rle

    return mask_from_rle(dict(ann.rle))


def bbox_of_mask(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Tight pixel box (x0, y0, x1, y1) inclusive of a mask, or None when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def xywh_of_mask(mask: np.ndarray) -> tuple[float, float, float, float]:
    b = bbox_of_mask(mask)
    if b is None:
        return 0.0, 0.0, 0.0, 0.0
    return float(b[0]), float(b[1]), float(b[2] - b[0] + 1), float(b[3] - b[1] + 1)


def png_bytes_from_mask(mask: np.ndarray) -> bytes:
    """A bool/0-1 mask as a 1-bit PNG (what LabelMe writes)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(mask, dtype=bool)).save(buf, format="PNG")
    return buf.getvalue()


def mask_from_png_bytes(data: bytes, *, source: object) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            arr = np.asarray(img)
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise InputError(source, f"mask is not a readable PNG ({err})") from None
    if arr.ndim == 3:
        arr = arr[..., 0] if arr.shape[2] < 4 else arr[..., 3]
    return arr > 0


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


# -- polygons -----------------------------------------------------------------------------------------------------

def _loops_from_mask(mask: np.ndarray) -> list[np.ndarray]:
    """Closed loops of the pixel-edge boundary, each an (N, 2) int array of corner (x, y) points."""
    m = np.pad(np.asarray(mask, dtype=bool), 1)
    # Directed unit edges with the region on the right (screen coordinates, y down), in padded indices.
    edges: dict[tuple[int, int], list[tuple[int, int]]] = {}
    inside = m[1:-1, 1:-1]

    def add(sel: np.ndarray, start: tuple[int, int], end: tuple[int, int]) -> None:
        rr, cc = np.nonzero(sel)
        for r, c in zip(rr.tolist(), cc.tolist()):
            a = (c + start[0], r + start[1])
            b = (c + end[0], r + end[1])
            edges.setdefault(a, []).append(b)

    add(inside & ~m[:-2, 1:-1], (0, 0), (1, 0))    # top side: left → right
    add(inside & ~m[1:-1, 2:], (1, 0), (1, 1))     # right side: down
    add(inside & ~m[2:, 1:-1], (1, 1), (0, 1))     # bottom side: right → left
    add(inside & ~m[1:-1, :-2], (0, 1), (0, 0))    # left side: up
    loops = []
    for start in sorted(edges):
        while edges.get(start):
            pts = [start]
            cur = start
            prev_dir = None
            while True:
                outs = edges[cur]
                if len(outs) > 1 and prev_dir is not None:
                    # At a pinch (two pixels touching corner to corner) turn right: keeps pieces apart.
                    right = (-prev_dir[1], prev_dir[0])
                    pick = next((o for o in outs if (o[0] - cur[0], o[1] - cur[1]) == right), outs[0])
                    outs.remove(pick)
                    nxt = pick
                else:
                    nxt = outs.pop()
                prev_dir = (nxt[0] - cur[0], nxt[1] - cur[1])
                cur = nxt
                if cur == start:
                    break
                pts.append(cur)
            arr = np.asarray(pts, dtype=np.int64)
            # keep corners only
            prev = np.roll(arr, 1, axis=0)
            nxt = np.roll(arr, -1, axis=0)
            d1 = arr - prev
            d2 = nxt - arr
            corner = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) != 0
            loops.append(arr[corner])
    return loops


def polygon_from_mask(mask: np.ndarray) -> np.ndarray:
    """One polygon (N, 2) float (x, y) tracing a mask's pixel edges; several pieces and holes are joined by
    zero-width axis-aligned bridges (there and back), so even-odd filling reproduces the mask exactly.
    Empty mask → shape (0, 2)."""
    b = bbox_of_mask(np.asarray(mask, dtype=bool))
    if b is None:
        return np.zeros((0, 2), dtype=np.float64)
    x0, y0, x1, y1 = b
    offset = np.array([x0, y0], dtype=np.int64)
    loops = [loop + offset for loop in _loops_from_mask(np.asarray(mask, dtype=bool)[y0:y1 + 1, x0:x1 + 1])]
    if not loops:
        return np.zeros((0, 2), dtype=np.float64)
    first = loops[0]
    anchor = first[0]
    pts = [first, anchor[None, :]]
    for loop in loops[1:]:
        p = loop[0]
        elbow = np.array([[p[0], anchor[1]]])
        pts += [elbow, loop, p[None, :], elbow, anchor[None, :]]
    poly = np.concatenate(pts, axis=0).astype(np.float64)
    # drop consecutive duplicates (the closing point equals the first)
    keep = np.ones(len(poly), dtype=bool)
    keep[1:] = np.any(poly[1:] != poly[:-1], axis=1)
    poly = poly[keep]
    if len(poly) > 1 and np.array_equal(poly[0], poly[-1]):
        poly = poly[:-1]
    return poly


def mask_from_polygons(polygons: Sequence[np.ndarray], *, height: int, width: int) -> np.ndarray:
    """Even-odd fill of closed polygons (each (N, 2) x, y in continuous pixel coordinates) sampled at pixel
    centres; several polygons are combined by the same even-odd rule."""
    rows_list, xs_list = [], []
    for poly in polygons:
        p = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
        if len(p) < 3:
            continue
        a = p
        b = np.roll(p, -1, axis=0)
        y0 = np.minimum(a[:, 1], b[:, 1])
        y1 = np.maximum(a[:, 1], b[:, 1])
        nonflat = y1 > y0
        a, b, y0, y1 = a[nonflat], b[nonflat], y0[nonflat], y1[nonflat]
        # rows r whose centre r + 0.5 lies in [y0, y1)
        r0 = np.clip(np.ceil(y0 - 0.5), 0, height).astype(np.int64)
        r1 = np.clip(np.ceil(y1 - 0.5), 0, height).astype(np.int64)
        counts = r1 - r0
        if counts.sum() == 0:
            continue
        idx = np.repeat(np.arange(len(a)), counts)
        rows = np.concatenate([np.arange(s, e) for s, e in zip(r0.tolist(), r1.tolist()) if e > s])
        yc = rows + 0.5
        ax, ay, bx, by = a[idx, 0], a[idx, 1], b[idx, 0], b[idx, 1]
        xs = ax + (yc - ay) * (bx - ax) / (by - ay)
        rows_list.append(rows)
        xs_list.append(xs)
    out = np.zeros((height, width), dtype=bool)
    if not rows_list:
        return out
    rows = np.concatenate(rows_list)
    xs = np.concatenate(xs_list)
    cols = np.clip(np.ceil(xs - 0.5), 0, width).astype(np.int64)
    # work inside the rows and columns the crossings span
    r0, r1 = int(rows.min()), int(rows.max()) + 1
    c0, c1 = int(cols.min()), int(cols.max()) + 1
    toggles = np.zeros((r1 - r0, c1 - c0 + 1), dtype=np.int32)
    np.add.at(toggles, (rows - r0, cols - c0), 1)
    inside = (np.cumsum(toggles, axis=1)[:, : c1 - c0] & 1).astype(bool)
    c_end = min(c1, width)
    out[r0:r1, c0:c_end] = inside[:, : c_end - c0]
    return out


# -- XML ----------------------------------------------------------------------------------------------------------

def parse_xml(text: str | bytes, *, source: object):
    """ElementTree root, InputError with line and column on malformed XML."""
    import xml.etree.ElementTree as ET

    try:
        return ET.fromstring(text)
    except ET.ParseError as err:
        line, col = err.position
        raise InputError(source, f"malformed XML at line {line} column {col + 1}: {str(err).split(':')[0]}") from None


def read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read: {err}") from None
