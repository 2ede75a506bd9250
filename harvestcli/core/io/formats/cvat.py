"""CVAT for images 1.1 XML: one `annotations.xml` with an `<image>` per frame, images under `images/`.

Each object is a `<box label xtl ytl xbr ybr occluded z_order>` and, when it has a mask, a `<mask label rle
left top width height>` in the same `group_id`. CVAT's mask RLE counts alternating runs of 0s and 1s over the
mask's tight box, row-major, starting with 0s; `width`/`height` are the box's size in pixels. Masks are
therefore bit-exact and boxes exact to 1e-6 px (CVAT itself writes 2 decimals). A score is a `score`
attribute, declared as a text attribute of each label in `<meta>` so CVAT accepts it; `occluded="1"` and
CVAT's `source` (`auto` for `harvest label`'s labels, whose COCO annotations carry `"source": "auto"`; `manual`
when none is recorded, and not recorded on reading) round-trip through the annotation's `extra`.

Reading also takes `<polygon points="x,y;x,y;...">` (filled by the even-odd rule at pixel centres) and
rotated boxes (their axis-aligned envelope, counted in the notes); shapes sharing a label and a `group_id`
form one object. `points`, `polyline`, `ellipse`, `cuboid`, `skeleton` and `<tag>`s are skipped and counted;
CVAT for video (`<track>`) is refused. Not carried: iscrowd, other extra fields, ids (reading numbers images
and objects 1.. in file order), other attributes.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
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
    lost_notes,
    output_names,
    parse_xml,
    place_images,
)
from harvestcli.core.io.formats.coco import rle_from_mask
from harvestcli.core.io.formats.masks import bbox_of_mask, mask_from_polygons, mask_of, xywh_of_mask
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Annotation, Dataset, ImageEntry

_COLOURS = ("#ff2000", "#8c5a2b", "#33ddff", "#fa7dbb", "#3df53d", "#ffcc33")
_SKIPPED = ("points", "polyline", "ellipse", "cuboid", "skeleton", "tag")
SOURCES = ("manual", "auto", "semi-auto", "file", "consensus")  # the values CVAT gives a shape's `source`


# -- CVAT's mask RLE ----------------------------------------------------------------------------------------------

def cvat_rle_from_mask(crop: np.ndarray) -> list[int]:
    """Row-major run lengths of alternating 0s and 1s, starting with 0s (a leading 0 when the crop starts with 1)."""
    flat = np.asarray(crop, dtype=bool).ravel()
    if flat.size == 0:
        return []
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    return ([0] + runs) if flat[0] else runs


def mask_from_cvat_rle(counts: Sequence[int], *, width: int, height: int, source: object = "rle") -> np.ndarray:
    total = sum(counts)
    if total != width * height:
        raise InputError(source, f"mask rle covers {total} pixels but its box is {width}x{height} = {width * height}")
    values = np.zeros(len(counts), dtype=bool)
    values[1::2] = True
    return np.repeat(values, counts).reshape(height, width)


# -- pure conversions ---------------------------------------------------------------------------------------------

def _float_attr(el: ET.Element, name: str, *, where: str, source: object) -> float:
    v = el.get(name)
    if v is None:
        raise InputError(source, f"{where}: missing attribute '{name}'")
    try:
        f = float(v)
    except ValueError:
        raise InputError(source, f"{where}: '{name}' = {v!r} is not a number") from None
    if not math.isfinite(f):
        raise InputError(source, f"{where}: '{name}' = {v!r} is not finite")
    return f


def cvat_xml_to_dataset(text: str | bytes, *, source: object, notes: list[str] | None = None) -> Dataset:
    """Parse a CVAT for images 1.1 `annotations.xml` into a Dataset (root unset)."""
    root = parse_xml(text, source=source)
    if root.tag != "annotations":
        raise InputError(source, f"not a CVAT file: root element is <{root.tag}>, expected <annotations>")
    if root.find("track") is not None:
        raise InputError(source, "holds <track>s (CVAT for video 1.1); export the task as 'CVAT for images 1.1'")
    cats = CategoryMap()
    for label in root.iterfind("meta/*/labels/label"):
        name = (label.findtext("name") or "").strip()
        if name:
            cats.id_for(name)
    images: list[ImageEntry] = []
    anns: list[Annotation] = []
    skipped: dict[str, int] = {}
    rotated = 0
    for i, el in enumerate(root.iter("image")):
        where = f"<image> {i + 1}"
        name = el.get("name")
        if not name:
            raise InputError(source, f"{where}: missing attribute 'name'")
        where = f"image {name!r}"
        try:
            width, height = int(el.get("width", "")), int(el.get("height", ""))
        except ValueError:
            raise InputError(source, f"{where}: 'width' and 'height' must be integers") from None
        if width <= 0 or height <= 0:
            raise InputError(source, f"{where}: size {width}x{height}")
        im = ImageEntry(id=len(images) + 1, file_name=name, width=width, height=height)
        images.append(im)
        groups: dict[Any, dict[str, Any]] = {}
        order: list[Any] = []
        for j, sh in enumerate(el):
            swhere = f"{where}, shape {j + 1} <{sh.tag}>"
            if sh.tag in _SKIPPED:
                skipped[sh.tag] = skipped.get(sh.tag, 0) + 1
                continue
            if sh.tag not in ("box", "mask", "polygon"):
                skipped[sh.tag] = skipped.get(sh.tag, 0) + 1
                continue
            label = sh.get("label")
            if not label:
                raise InputError(source, f"{swhere}: missing attribute 'label'")
            gid = sh.get("group_id")
            key = (label, gid) if gid not in (None, "", "0") else ("#", j)
            if key not in groups:
                groups[key] = {"label": label, "box": None, "mask": None, "score": None, "extra": {}}
                order.append(key)
            g = groups[key]
            for attr in sh.iterfind("attribute"):
                if attr.get("name") == "score" and (attr.text or "").strip():
                    try:
                        g["score"] = float(attr.text)
                    except ValueError:
                        raise InputError(source, f"{swhere}: score {attr.text!r} is not a number") from None
            if sh.get("occluded", "0") not in ("0", ""):
                g["extra"]["occluded"] = 1
            if sh.get("source") in SOURCES[1:]:
                g["extra"]["source"] = sh.get("source")
            if sh.tag == "box":
                x0, y0 = (_float_attr(sh, k, where=swhere, source=source) for k in ("xtl", "ytl"))
                x1, y1 = (_float_attr(sh, k, where=swhere, source=source) for k in ("xbr", "ybr"))
                if x1 < x0 or y1 < y0:
                    raise InputError(source, f"{swhere}: xbr < xtl or ybr < ytl")
                angle = float(sh.get("rotation", "0") or 0)
                if angle % 360:
                    rotated += 1
                    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
                    a = math.radians(angle)
                    hw = (abs((x1 - x0) * math.cos(a)) + abs((y1 - y0) * math.sin(a))) / 2
                    hh = (abs((x1 - x0) * math.sin(a)) + abs((y1 - y0) * math.cos(a))) / 2
                    x0, x1, y0, y1 = cx - hw, cx + hw, cy - hh, cy + hh
                if g["box"] is None:
                    g["box"] = (x0, y0, x1 - x0, y1 - y0)
                continue
            if sh.tag == "mask":
                rle_text = sh.get("rle")
                if rle_text is None:
                    raise InputError(source, f"{swhere}: missing attribute 'rle'")
                try:
                    counts = [int(v) for v in rle_text.replace(" ", "").split(",") if v != ""]
                except ValueError:
                    raise InputError(source, f"{swhere}: 'rle' must be comma-separated integers") from None
                if any(c < 0 for c in counts):
                    raise InputError(source, f"{swhere}: 'rle' holds a negative count")
                left, top, mw, mh = (int(_float_attr(sh, k, where=swhere, source=source))
                                     for k in ("left", "top", "width", "height"))
                crop = mask_from_cvat_rle(counts, width=mw, height=mh, source=f"{source}: {swhere}")
                m = np.zeros((height, width), dtype=bool)
                dx0, dy0, dx1, dy1 = max(0, left), max(0, top), min(width, left + mw), min(height, top + mh)
                if dx1 > dx0 and dy1 > dy0:
                    m[dy0:dy1, dx0:dx1] = crop[dy0 - top:dy1 - top, dx0 - left:dx1 - left]
            else:
                pts_text = sh.get("points")
                if not pts_text:
                    raise InputError(source, f"{swhere}: missing attribute 'points'")
                try:
                    pts = np.array([[float(v) for v in p.split(",")] for p in pts_text.split(";")])
                except ValueError:
                    raise InputError(source, f"{swhere}: 'points' must be 'x,y;x,y;...'") from None
                if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
                    raise InputError(source, f"{swhere}: a polygon needs at least 3 'x,y' points")
                m = mask_from_polygons([pts], height=height, width=width)
                if g["box"] is None and key[0] == "#":
                    x0, y0 = pts.min(axis=0)
                    x1, y1 = pts.max(axis=0)
                    g["box"] = (float(x0), float(y0), float(x1 - x0), float(y1 - y0))
            g["mask"] = m if g["mask"] is None else (g["mask"] | m)
        for key in order:
            g = groups[key]
            m = g["mask"]
            box = g["box"] if g["box"] is not None else xywh_of_mask(m)
            rle = rle_from_mask(m) if m is not None and m.any() else None
            anns.append(Annotation(id=len(anns) + 1, image_id=im.id, category_id=cats.id_for(g["label"]),
                                   bbox_xywh=box, score=g["score"], rle=rle, extra=g["extra"]))
    if notes is not None:
        if skipped:
            notes.append("CVAT shapes skipped (no box or mask): "
                         + ", ".join(f"{n} {k}" for k, n in sorted(skipped.items())))
        if rotated:
            notes.append(f"{rotated} rotated boxes read as their axis-aligned envelope")
    return Dataset(images=images, annotations=anns, categories=cats.categories)


def dataset_to_cvat_xml(ds: Dataset, *, names_by_image: Mapping[int, str] | None = None, masks: bool = True,
                        progress: ProgressFn | None = None) -> str:
    """CVAT for images 1.1 XML of `ds`; `progress` wraps the per-image loop (see `core.progress`)."""
    names = category_names(ds)
    with_score = any(a.score is not None for a in ds.annotations)
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    meta = ET.SubElement(root, "meta")
    task = ET.SubElement(meta, "task")
    ET.SubElement(task, "name").text = "harvest"
    ET.SubElement(task, "size").text = str(len(ds.images))
    ET.SubElement(task, "mode").text = "annotation"
    labels = ET.SubElement(task, "labels")
    for k, c in enumerate(ds.categories):
        lab = ET.SubElement(labels, "label")
        ET.SubElement(lab, "name").text = names[int(c["id"])]
        ET.SubElement(lab, "color").text = _COLOURS[k % len(_COLOURS)]
        ET.SubElement(lab, "type").text = "any"
        attrs = ET.SubElement(lab, "attributes")
        if with_score:
            a = ET.SubElement(attrs, "attribute")
            ET.SubElement(a, "name").text = "score"
            ET.SubElement(a, "mutable").text = "False"
            ET.SubElement(a, "input_type").text = "text"
            ET.SubElement(a, "default_value").text = ""
            ET.SubElement(a, "values").text = ""
    by_image = ds.annotations_by_image()
    for idx, im in enumerate(tracked(ds.images, progress=progress, stage="writing labels")):
        el = ET.SubElement(root, "image", {"id": str(idx), "name": (names_by_image or {}).get(im.id, im.file_name),
                                           "width": str(im.width), "height": str(im.height)})
        group = 0
        for ann in by_image.get(im.id, []):
            m = mask_of(ann) if masks else None
            b = bbox_of_mask(m) if m is not None else None
            occluded = "1" if ann.extra.get("occluded") else "0"
            source = ann.extra.get("source") if ann.extra.get("source") in SOURCES else "manual"
            x0, y0, x1, y1 = ann.box_xyxy
            attrs = {"label": names[ann.category_id], "source": source, "occluded": occluded,
                     "xtl": fmt_num(x0), "ytl": fmt_num(y0), "xbr": fmt_num(x1), "ybr": fmt_num(y1), "z_order": "0"}
            if b is not None:
                group += 1
                attrs["group_id"] = str(group)
            box = ET.SubElement(el, "box", attrs)
            if ann.score is not None:
                ET.SubElement(box, "attribute", {"name": "score"}).text = repr(float(ann.score))
            if b is not None:
                bx0, by0, bx1, by1 = b
                counts = cvat_rle_from_mask(m[by0:by1 + 1, bx0:bx1 + 1])
                ET.SubElement(el, "mask", {
                    "label": names[ann.category_id], "source": source, "occluded": occluded,
                    "rle": ", ".join(str(c) for c in counts), "left": str(bx0), "top": str(by0),
                    "width": str(bx1 - bx0 + 1), "height": str(by1 - by0 + 1), "z_order": "0",
                    "group_id": str(group)})
    ET.indent(root, space="  ")
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


# -- files --------------------------------------------------------------------------------------------------------

def find_cvat_xml(p: Path) -> Path | None:
    if p.is_file():
        return p
    for name in ("annotations.xml", "annotation.xml"):
        if (p / name).is_file():
            return p / name
    return None


def is_cvat_xml(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError:
        return False
    return b"<annotations" in head


def load_cvat(path: str | os.PathLike[str], *, check_images: bool = False, notes: list[str] | None = None,
              progress: ProgressFn | None = None) -> Dataset:
    """Read a CVAT for images 1.1 `annotations.xml` (or a folder holding one, images in `images/`).
    `progress` wraps the image check's loop (see `core.progress`)."""
    p = Path(path)
    xml_path = find_cvat_xml(p)
    if xml_path is None:
        raise InputError(p, "no annotations.xml (CVAT for images 1.1) found")
    ds = cvat_xml_to_dataset(read_text(xml_path).encode("utf-8"), source=xml_path, notes=notes)
    base = xml_path.parent
    root = base / "images" if (base / "images").is_dir() else base
    if root != base and ds.images and not (root / ds.images[0].file_name).is_file() and (base / ds.images[0].file_name).is_file():
        root = base
    ds.root = root
    if check_images:
        for im in tracked(ds.images, progress=progress, stage="checking images"):
            if not (root / im.file_name).is_file():
                raise InputError(xml_path, f"image {im.file_name!r}: image file not found (looked for "
                                 f"{root / im.file_name})")
    return ds


def save_cvat(ds: Dataset, out_dir: str | os.PathLike[str], *, images: str = "link", masks: bool = True,
              progress: ProgressFn | None = None) -> SaveResult:
    """Write `out_dir/annotations.xml` and the images under `out_dir/images/` (CVAT's import layout).
    `progress` wraps the per-image loops (see `core.progress`)."""
    out = Path(out_dir)
    result = SaveResult(path=out / "annotations.xml", format="cvat", images=len(ds.images),
                        annotations=len(ds.annotations))
    rel = output_names(ds)
    place_images(ds, out_dir=out / "images", names=rel, mode=images, result=result, progress=progress)
    write_text(out / "annotations.xml", dataset_to_cvat_xml(ds, names_by_image=rel, masks=masks, progress=progress))
    result.files += 1
    result.notes += lost_notes(ds, fmt="CVAT", scores=True, masks=masks, carried=("occluded", "source"))
    return result
