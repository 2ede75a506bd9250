"""YOLO (Ultralytics) labels: one `labels/NAME.txt` per `images/NAME.*`, plus `data.yaml`.

Label files sit where Ultralytics looks for them (the last `images/` of the image's path made `labels/`, the
suffix `.txt`); a COCO `file_name` `images/sub/x.jpg` is written as `images/sub/x.jpg` + `labels/sub/x.txt`.
Reading also takes the mirror layout `images/images/x.jpg` + `labels/images/x.txt` (older writes).

Each line is `class cx cy w h` (box centre and size normalised by the image width/height; class = the index
of the category in `names`, 0 = apple, 1 = branch), or, for instance masks, YOLO-seg `class x1 y1 x2 y2 ...`
(a normalised polygon). Reading also accepts a trailing confidence (`class cx cy w h conf`, what
`predict save_conf` writes) as the score.

What the format carries, as written and read here:
- Boxes: to 1e-8 of the image size (8 decimals), i.e. far below 0.01 px. Boxes beyond the image are clipped
  to it (YOLO cannot hold them); `SaveResult.notes` counts them.
- Masks: written as one polygon per object that traces the mask's pixel edges, with pieces and holes joined
  by zero-width bridges; read back with even-odd filling at pixel centres, so masks written here come back
  bit-exact. Polygons from other tools are rasterised the same way (an approximation of what they meant).
- YOLO-seg has no separate box: an object with a mask reads back with its mask's extent as its box, so a box
  that differs from its mask's extent (e.g. an amodal box around a partly hidden apple) is lost; the writer
  counts those. Objects without a mask in a file that has masks are written as 4-corner rectangles and read
  back as boxes without masks (so a mask that is exactly an axis-aligned rectangle reads back as a box only).
- Not carried: scores (training tools reject a 6th column, so none is written), iscrowd, annotation and
  image extra fields, image ids (reading numbers images 1.. in name order) and annotation ids.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.atomic import write_text
from harvestcli.core.errors import InputError
from harvestcli.core.io.documents import read_text
from harvestcli.core.io.formats._common import (
    CategoryMap,
    SaveResult,
    category_names,
    fmt_num,
    image_size_wh,
    lost_notes,
    output_names,
    place_images,
)
from harvestcli.core.io.formats.coco import rle_from_mask
from harvestcli.core.io.formats.masks import mask_from_polygons, mask_of, polygon_from_mask, xywh_of_mask
from harvestcli.core.io.images import IMAGE_SUFFIXES
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Annotation, Dataset, ImageEntry

_TOL = 1e-6
_DECIMALS = 8


def _line_error(source: object, line: int, problem: str) -> InputError:
    err = InputError(None, f"{source} line {line}: {problem}")
    err.path = str(source)
    return err


# -- pure conversions ---------------------------------------------------------------------------------------------

def yolo_lines_to_annotations(
    text: str,
    *,
    size_wh: tuple[int, int],
    category_ids: Sequence[int],
    image_id: int = 1,
    first_id: int = 1,
    source: object = "labels",
    names: Sequence[str] | None = None,
) -> list[Annotation]:
    """Parse a YOLO label file's text. `category_ids[i]` is the category of class index i."""
    width, height = size_wh
    anns: list[Annotation] = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        parts = line.split()
        n = len(parts)
        if n < 5:
            raise _line_error(source, lineno, f"expected 5 values (class cx cy w h), got {n}")
        try:
            values = [float(p) for p in parts]
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise _line_error(source, lineno, f"{bad!r} is not a number") from None
        if not all(math.isfinite(v) for v in values):
            raise _line_error(source, lineno, "holds a non-finite value")
        cls_f = values[0]
        if cls_f != int(cls_f) or cls_f < 0:
            raise _line_error(source, lineno, f"class index must be a non-negative integer, got {parts[0]!r}")
        cls = int(cls_f)
        if cls >= len(category_ids):
            known = ", ".join(f"{i} {nm}" for i, nm in enumerate(names)) if names else f"0..{len(category_ids) - 1}"
            raise _line_error(source, lineno, f"class index {cls} out of range ({len(category_ids)} classes: {known})")
        score = None
        if n <= 6:
            cx, cy, w, h = values[1:5]
            if n == 6:
                score = values[5]
            if not all(-_TOL <= v <= 1 + _TOL for v in (cx, cy, w, h)) or (
                cx - w / 2 < -_TOL or cy - h / 2 < -_TOL or cx + w / 2 > 1 + _TOL or cy + h / 2 > 1 + _TOL
            ):
                raise _line_error(source, lineno, f"box outside [0, 1] (cx cy w h = {' '.join(parts[1:5])})")
            box = ((cx - w / 2) * width, (cy - h / 2) * height, w * width, h * height)
            anns.append(Annotation(id=first_id + len(anns), image_id=image_id, category_id=category_ids[cls],
                                   bbox_xywh=_clean_box(box), score=score))
            continue
        coords = values[1:]
        if len(coords) % 2:
            score = coords[-1]
            coords = coords[:-1]
        if len(coords) < 6:
            raise _line_error(source, lineno, f"a polygon needs at least 3 points, got {len(coords) // 2}")
        pts = np.asarray(coords, dtype=np.float64).reshape(-1, 2)
        if pts.min() < -_TOL or pts.max() > 1 + _TOL:
            raise _line_error(source, lineno, "polygon point outside [0, 1]")
        pts = np.clip(pts, 0.0, 1.0) * np.array([width, height], dtype=np.float64)
        x0, y0 = pts.min(axis=0)
        x1, y1 = pts.max(axis=0)
        box = _clean_box((x0, y0, x1 - x0, y1 - y0))
        rle = None
        if not _is_rectangle(pts):
            rle = rle_from_mask(mask_from_polygons([pts], height=height, width=width))
        anns.append(Annotation(id=first_id + len(anns), image_id=image_id, category_id=category_ids[cls],
                               bbox_xywh=box, score=score, rle=rle))
    return anns


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _clean_box(box: Sequence[float]) -> tuple[float, float, float, float]:
    # Normalised values written with 8 decimals come back a hair off integers; snap within 1e-4 px.
    out = []
    for v in box:
        r = round(v)
        out.append(float(r) if abs(v - r) < 1e-4 else float(v))
    x, y, w, h = out
    return x, y, max(w, 0.0), max(h, 0.0)


def _is_rectangle(pts: np.ndarray) -> bool:
    if len(pts) != 4:
        return False
    xs = np.round(pts[:, 0], 6)
    ys = np.round(pts[:, 1], 6)
    if len(set(xs.tolist())) > 2 or len(set(ys.tolist())) > 2:  # a zero-width/height box's corners count too
        return False
    # consecutive points share x or y (an axis-aligned rectangle traced around)
    d = np.roll(pts, -1, axis=0) - pts
    return bool(np.all((np.abs(d[:, 0]) < 1e-9) | (np.abs(d[:, 1]) < 1e-9)))


def annotations_to_yolo_lines(
    anns: Sequence[Annotation],
    *,
    size_wh: tuple[int, int],
    class_index: Mapping[int, int],
    segments: bool = False,
    stats: dict[str, int] | None = None,
) -> str:
    """YOLO label text for one image's annotations. With `segments`, objects with masks become polygons and
    the others 4-corner rectangles. `stats` (if given) counts 'clipped', 'box_lost' and 'empty_mask'."""
    width, height = size_wh
    st = stats if stats is not None else {}
    lines = []
    for ann in anns:
        cls = class_index[ann.category_id]
        mask = mask_of(ann) if segments else None
        if mask is not None and mask.any():
            poly = polygon_from_mask(mask) / np.array([width, height], dtype=np.float64)
            if any(abs(a - b) > 0.005 for a, b in zip(xywh_of_mask(mask), ann.bbox_xywh)):
                st["box_lost"] = st.get("box_lost", 0) + 1
            lines.append(" ".join([str(cls)] + [fmt_num(v, decimals=_DECIMALS) for v in poly.ravel()]))
            continue
        if mask is not None:
            st["empty_mask"] = st.get("empty_mask", 0) + 1
        x, y, w, h = ann.bbox_xywh
        x0, y0 = min(max(0.0, x), float(width)), min(max(0.0, y), float(height))
        x1, y1 = min(float(width), x + w), min(float(height), y + h)
        if (x0, y0, x1, y1) != (x, y, x + w, y + h):
            st["clipped"] = st.get("clipped", 0) + 1
        x1, y1 = max(x1, x0), max(y1, y0)
        if segments:
            corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) / np.array([width, height])
            lines.append(" ".join([str(cls)] + [fmt_num(v, decimals=_DECIMALS) for v in corners.ravel()]))
        else:
            vals = ((x0 + x1) / 2 / width, (y0 + y1) / 2 / height, (x1 - x0) / width, (y1 - y0) / height)
            lines.append(" ".join([str(cls)] + [fmt_num(v, decimals=_DECIMALS) for v in vals]))
    return "".join(line + "\n" for line in lines)


def parse_data_yaml(text: str, *, source: object) -> dict[str, Any]:
    """`data.yaml` → {'names': [...], 'path': str | None, 'splits': {split: [entries]}}."""
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1} column {mark.column + 1}" if mark is not None else ""
        raise InputError(source, f"malformed YAML{where}: {getattr(err, 'problem', None) or err}") from None
    if not isinstance(data, dict):
        raise InputError(source, "data.yaml must be a mapping with 'names' and 'train'/'val'")
    names = data.get("names")
    if isinstance(names, dict):
        try:
            keys = sorted(int(k) for k in names)
        except (TypeError, ValueError):
            raise InputError(source, "'names' keys must be class indices 0, 1, ...") from None
        if keys != list(range(len(keys))):
            raise InputError(source, f"'names' must number classes 0..{len(keys) - 1} without gaps, got {keys}")
        names = [str(names[k] if k in names else names[str(k)]) for k in keys]
    elif isinstance(names, list):
        names = [str(n) for n in names]
    elif names is None:
        raise InputError(source, "missing key 'names'")
    else:
        raise InputError(source, "'names' must be a list or a mapping of class index to name")
    nc = data.get("nc")
    if nc is not None and nc != len(names):
        raise InputError(source, f"'nc' is {nc} but 'names' lists {len(names)} classes")
    splits: dict[str, list[str]] = {}
    for split in ("train", "val", "test"):
        entry = data.get(split)
        if entry is None:
            continue
        entries = entry if isinstance(entry, list) else [entry]
        if not all(isinstance(e, str) for e in entries):
            raise InputError(source, f"'{split}' must be a folder, a .txt list of images, or a list of those")
        splits[split] = entries
    path = data.get("path")
    return {"names": names, "path": None if path is None else str(path), "splits": splits}


def data_yaml_text(names: Sequence[str], *, path: str, train: str = "images", val: str = "images") -> str:
    import yaml

    body = {"path": path, "train": train, "val": val, "names": {i: n for i, n in enumerate(names)}}
    return yaml.safe_dump(body, sort_keys=False, allow_unicode=True)


# -- folders ------------------------------------------------------------------------------------------------------

def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def label_path_for(image: Path) -> Path:
    """Ultralytics' rule: the last `/images/` in the path becomes `/labels/`, the suffix `.txt`; an image
    outside any `images/` folder has its label file beside it."""
    parts = list(image.parts)
    for i in range(len(parts) - 2, -1, -1):
        if parts[i] == "images":
            parts[i] = "labels"
            return Path(*parts).with_suffix(".txt")
    return image.with_suffix(".txt")


def _label_file(image: Path, *, base: Path) -> Path:
    """The label file of `image`: where Ultralytics' rule puts it (`label_path_for`) when it is there, else
    where the mirror layout puts it (an earlier `images` folder inside `base` swapped for `labels`, e.g.
    `labels/images/x.txt` for `images/images/x.jpg`, what older versions of this writer made); the rule's path
    when neither exists."""
    rule = label_path_for(image)
    if rule.is_file():
        return rule
    try:
        rel = image.relative_to(base).parts
    except ValueError:
        return rule
    for i in range(len(rel) - 2, -1, -1):
        if rel[i] == "images":
            cand = base.joinpath(*rel[:i], "labels", *rel[i + 1:]).with_suffix(".txt")
            if cand.is_file():
                return cand
    return rule


def find_yaml(folder: Path) -> Path | None:
    for name in ("data.yaml", "data.yml", "dataset.yaml"):
        if (folder / name).is_file():
            return folder / name
    return None


def _list_split(entry: str, *, base: Path, yaml_path: Path) -> list[Path]:
    p = Path(entry)
    if not p.is_absolute():
        p = base / p
    if p.is_dir():
        return _images_in(p)
    if p.is_file() and p.suffix == ".txt":
        out = []
        for line in p.read_text(encoding="utf-8").splitlines():
            line = line.strip()
            if not line:
                continue
            q = Path(line)
            if line.startswith("./"):
                q = p.parent / line[2:]
            elif not q.is_absolute():
                q = base / q
            out.append(q)
        return out
    raise InputError(yaml_path, f"image folder or list {entry!r} not found (looked for {p})")


def load_yolo(path: str | os.PathLike[str], *, notes: list[str] | None = None,
              progress: ProgressFn | None = None) -> Dataset:
    """Read a YOLO dataset: a `data.yaml`, or a folder holding one, or `images/` + `labels/`, or images with
    `.txt` files beside them (+ `classes.txt`, LabelImg's YOLO layout). `progress` wraps the per-image loop
    (see `core.progress`)."""
    p = Path(path)
    notes = notes if notes is not None else []
    yaml_path = p if p.is_file() else find_yaml(p)
    if yaml_path is not None:
        meta = parse_data_yaml(read_text(yaml_path), source=yaml_path)
        names = meta["names"]
        base = yaml_path.parent
        if meta["path"]:
            cand = Path(meta["path"])
            cand = cand if cand.is_absolute() else yaml_path.parent / cand
            if cand.is_dir():
                base = cand
            else:
                notes.append(f"{yaml_path}: 'path' {meta['path']!r} not found; using the folder of data.yaml")
        entries: list[str] = []
        for split_entries in meta["splits"].values():
            entries += [e for e in split_entries if e not in entries]
        if not entries:
            if (base / "images").is_dir():
                entries = ["images"]
            else:
                raise InputError(yaml_path, "lists no 'train'/'val' images")
        image_paths: list[Path] = []
        seen: set[Path] = set()
        for e in entries:
            for ip in _list_split(e, base=base, yaml_path=yaml_path):
                if ip not in seen:
                    seen.add(ip)
                    image_paths.append(ip)
        dirs = [base / e for e in entries if (base / e).is_dir()]
        root = dirs[0] if len(dirs) == 1 and len(entries) == 1 else base
        label_source: Path = yaml_path
    else:
        if not p.is_dir():
            raise InputError(p, "not a YOLO dataset (expected data.yaml or a folder with images/ and labels/)")
        classes = p / "classes.txt"
        if not classes.is_file() and (p / "labels" / "classes.txt").is_file():
            classes = p / "labels" / "classes.txt"
        if classes.is_file():
            names = [n.strip() for n in read_text(classes).splitlines() if n.strip()]
        else:
            names = ["apple", "branch"]
            notes.append(f"{p}: no data.yaml or classes.txt; class 0 = apple, 1 = branch assumed")
        root = p / "images" if (p / "images").is_dir() else p
        image_paths = _images_in(root)
        label_source = p
        base = p
    cats = CategoryMap()
    category_ids = [cats.id_for(n) for n in names]
    images: list[ImageEntry] = []
    anns: list[Annotation] = []
    used_labels: set[Path] = set()
    missing_labels = 0
    for ip in tracked(image_paths, progress=progress, stage="reading labels"):
        if not ip.is_file():
            raise InputError(label_source, f"image file {ip} not found")
        width, height = image_size_wh(ip)  # as displayed: YOLO's fractions are of the EXIF-turned image
        try:
            rel = ip.relative_to(root).as_posix()
        except ValueError:
            rel = str(ip)
        im = ImageEntry(id=len(images) + 1, file_name=rel, width=width, height=height)
        images.append(im)
        lp = _label_file(ip, base=base)
        if not lp.is_file():
            missing_labels += 1
            continue
        used_labels.add(lp.resolve())
        anns += yolo_lines_to_annotations(read_text(lp), size_wh=(width, height), category_ids=category_ids,
                                          image_id=im.id, first_id=len(anns) + 1, source=lp, names=names)
    if missing_labels:
        notes.append(f"{missing_labels} images have no label file (read as images without objects)")
    # A label file with no image means the image was lost: say so rather than drop its objects.
    label_dirs = {label_path_for(ip).parent for ip in image_paths}
    if root.name == "images" and (root.parent / "labels").is_dir():
        label_dirs |= {d for d in (root.parent / "labels").rglob("*") if d.is_dir()} | {root.parent / "labels"}
    for d in sorted(label_dirs):
        for lp in sorted(d.glob("*.txt")) if d.is_dir() else []:
            if lp.name != "classes.txt" and lp.resolve() not in used_labels:
                raise InputError(lp, f"label file has no image (no {lp.stem}.* among the images)")
    if not images:
        raise InputError(label_source, "YOLO dataset holds no images")
    return Dataset(images=images, annotations=anns, categories=cats.categories, root=root)


def save_yolo(
    ds: Dataset, out_dir: str | os.PathLike[str], *, images: str = "link", segments: bool | None = None,
    progress: ProgressFn | None = None,
) -> SaveResult:
    """Write `out_dir/{data.yaml, images/, labels/}`. `segments=None` writes YOLO-seg polygons when any
    annotation has a mask; False writes boxes only. `progress` wraps the per-image loops (see `core.progress`)."""
    out = Path(out_dir)
    seg = any(a.rle is not None for a in ds.annotations) if segments is None else bool(segments)
    names_by_id = category_names(ds)
    class_index = {int(c["id"]): i for i, c in enumerate(ds.categories)}
    names = [names_by_id[int(c["id"])] for c in ds.categories]
    result = SaveResult(path=out / "data.yaml", format="yolo", images=len(ds.images),
                        annotations=len(ds.annotations))
    # Ultralytics' layout: images/X.jpg ↔ labels/X.txt; a COCO file_name `images/X.jpg` is not nested again
    rel = output_names(ds, strip_dir="images")
    place_images(ds, out_dir=out / "images", names=rel, mode=images, result=result, progress=progress)
    stats: dict[str, int] = {}
    by_image = ds.annotations_by_image()
    for im in tracked(ds.images, progress=progress, stage="writing labels"):
        text = annotations_to_yolo_lines(by_image.get(im.id, []), size_wh=(im.width, im.height),
                                         class_index=class_index, segments=seg, stats=stats)
        write_text(label_path_for(out / "images" / rel[im.id]), text)
        result.files += 1
    write_text(out / "data.yaml", data_yaml_text(names, path=str(out.resolve())))
    result.files += 1
    result.notes += lost_notes(ds, fmt="YOLO", scores=False, masks=seg)
    if stats.get("clipped"):
        result.notes.append(f"{stats['clipped']} boxes extended beyond their image and were clipped to it")
    if stats.get("box_lost"):
        result.notes.append(f"{stats['box_lost']} boxes differ from their mask's extent; YOLO-seg keeps the mask "
                            "and reads the box back as the mask's extent")
    if stats.get("empty_mask"):
        result.notes.append(f"{stats['empty_mask']} empty masks written as boxes")
    if images == "none":
        result.notes.append("images not copied: the YOLO folder needs them under images/ to be read back")
    return result
