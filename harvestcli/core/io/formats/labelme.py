"""LabelMe JSON: one `NAME.json` beside each image, `imagePath` relative to the JSON, `imageData: null`.

Each object is a `rectangle` shape (its box) and, when it has a mask, a LabelMe 5 `mask` shape with the same
`group_id`: `points` = the mask's tight pixel box `[[x1, y1], [x2, y2]]` (inclusive) and `mask` = a base64
PNG of that crop, exactly as LabelMe stores it, so masks round-trip bit-exact and boxes exactly (JSON
floats). A score is stored as an extra `score` key on the rectangle shape (LabelMe keeps unknown shape keys).

Reading also takes `polygon` and `circle` shapes (rasterised the way LabelMe does, with PIL, boundary
included); shapes sharing a label and a non-null `group_id` form one object (box from its rectangle if any,
else the extent of its mask). `point`, `line`, `linestrip` and other shapes are skipped and counted in the
notes. Not carried: iscrowd, annotation/image extra fields, ids (reading numbers them 1.. in file order).
"""

from __future__ import annotations

import base64
import binascii
import os
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from harvestcli.core.atomic import write_json
from harvestcli.core.errors import InputError
from harvestcli.core.io.formats._common import (
    CategoryMap,
    SaveResult,
    category_names,
    image_size_wh,
    lost_notes,
    output_names,
    place_images,
)
from harvestcli.core.io.formats.coco import read_json, rle_from_mask
from harvestcli.core.io.formats.masks import (
    bbox_of_mask,
    mask_from_png_bytes,
    mask_of,
    png_bytes_from_mask,
    xywh_of_mask,
)
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Annotation, Dataset, ImageEntry

LABELME_VERSION = "5.5.0"
_MASK_TYPES = ("mask", "polygon", "circle")


def _num_pair(p: Any) -> bool:
    return (isinstance(p, (list, tuple)) and len(p) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in p))


def _shape_mask(shape: Mapping[str, Any], *, where: str, source: object, height: int, width: int) -> np.ndarray:
    kind = shape["shape_type"]
    pts = shape["points"]
    if kind == "mask":
        data = shape.get("mask")
        if not isinstance(data, str) or len(pts) != 2:
            raise InputError(source, f"{where}: a mask shape needs 'mask' (base64 PNG) and two points")
        try:
            raw = base64.b64decode(data, validate=True)
        except (binascii.Error, ValueError):
            raise InputError(source, f"{where}: 'mask' is not valid base64") from None
        crop = mask_from_png_bytes(raw, source=f"{source}: {where}")
        x1, y1 = (int(round(v)) for v in pts[0])
        x2, y2 = (int(round(v)) for v in pts[1])
        if crop.shape != (y2 - y1 + 1, x2 - x1 + 1):
            raise InputError(source, f"{where}: mask is {crop.shape[1]}x{crop.shape[0]} but its points span "
                             f"{x2 - x1 + 1}x{y2 - y1 + 1}")
        full = np.zeros((height, width), dtype=bool)
        # place the crop, clipped to the image
        sx0, sy0 = max(0, -x1), max(0, -y1)
        dx0, dy0 = max(0, x1), max(0, y1)
        dx1, dy1 = min(width, x2 + 1), min(height, y2 + 1)
        if dx1 > dx0 and dy1 > dy0:
            full[dy0:dy1, dx0:dx1] = crop[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
        return full
    from PIL import Image, ImageDraw

    img = Image.new("L", (width, height), 0)
    draw = ImageDraw.Draw(img)
    xy = [tuple(float(v) for v in p) for p in pts]
    if kind == "circle":
        if len(xy) != 2:
            raise InputError(source, f"{where}: a circle needs two points (centre, a point on the circle)")
        (cx, cy), (px, py) = xy
        r = float(np.hypot(px - cx, py - cy))
        draw.ellipse([cx - r, cy - r, cx + r, cy + r], outline=1, fill=1)
    else:
        if len(xy) < 3:
            raise InputError(source, f"{where}: a polygon needs at least 3 points, got {len(xy)}")
        draw.polygon(xy, outline=1, fill=1)
    return np.asarray(img, dtype=np.uint8) > 0


def labelme_to_annotations(
    data: Any, *, source: object, categories: CategoryMap, image_id: int = 1, first_id: int = 1,
    size_wh: tuple[int, int] | None = None, skipped: dict[str, int] | None = None,
) -> tuple[dict[str, Any], list[Annotation]]:
    """One LabelMe JSON object → ({'imagePath', 'width', 'height'}, annotations). `size_wh` is used when
    the file has no imageWidth/imageHeight. Unsupported shape types are counted in `skipped`."""
    if not isinstance(data, dict) or not isinstance(data.get("shapes"), list):
        raise InputError(source, "not a LabelMe file: expected an object with a 'shapes' list")
    image_path = data.get("imagePath")
    if not isinstance(image_path, str) or not image_path:
        raise InputError(source, "missing 'imagePath'")
    width, height = data.get("imageWidth"), data.get("imageHeight")
    if not (isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0):
        if size_wh is None:
            raise InputError(source, "missing 'imageWidth'/'imageHeight'")
        width, height = size_wh
    skipped = skipped if skipped is not None else {}
    groups: dict[Any, dict[str, Any]] = {}
    order: list[Any] = []
    for i, shape in enumerate(data["shapes"]):
        where = f"shapes[{i}]"
        if not isinstance(shape, dict):
            raise InputError(source, f"{where}: expected an object")
        label = shape.get("label")
        if not isinstance(label, str) or not label:
            raise InputError(source, f"{where}: missing 'label'")
        kind = shape.get("shape_type") or "polygon"
        pts = shape.get("points")
        if not isinstance(pts, list) or not all(_num_pair(p) for p in pts):
            raise InputError(source, f"{where}: 'points' must be a list of [x, y] pairs")
        if kind not in ("rectangle",) + _MASK_TYPES:
            skipped[kind] = skipped.get(kind, 0) + 1
            continue
        gid = shape.get("group_id")
        key = (label, gid) if gid is not None else ("#", i)
        if key not in groups:
            groups[key] = {"label": label, "box": None, "mask": None, "score": None}
            order.append(key)
        g = groups[key]
        if "score" in shape and shape["score"] is not None:
            s = shape["score"]
            if not isinstance(s, (int, float)) or isinstance(s, bool):
                raise InputError(source, f"{where}: 'score' must be a number")
            g["score"] = float(s)
        if kind == "rectangle":
            if len(pts) != 2:
                raise InputError(source, f"{where}: a rectangle needs two points, got {len(pts)}")
            (xa, ya), (xb, yb) = pts
            if g["box"] is None:
                g["box"] = (min(xa, xb), min(ya, yb), abs(xb - xa), abs(yb - ya))
            continue
        sm = _shape_mask({**shape, "shape_type": kind, "points": pts}, where=where, source=source,
                         height=height, width=width)
        g["mask"] = sm if g["mask"] is None else (g["mask"] | sm)
    anns = []
    for key in order:
        g = groups[key]
        mask = g["mask"]
        box = g["box"] if g["box"] is not None else xywh_of_mask(mask)
        rle = rle_from_mask(mask) if mask is not None and mask.any() else None
        anns.append(Annotation(id=first_id + len(anns), image_id=image_id, category_id=categories.id_for(g["label"]),
                               bbox_xywh=box, score=g["score"], rle=rle))
    return {"imagePath": image_path, "width": width, "height": height}, anns


def annotations_to_labelme(
    image: ImageEntry, anns: Sequence[Annotation], *, names: Mapping[int, str], image_path: str, masks: bool = True
) -> dict[str, Any]:
    shapes: list[dict[str, Any]] = []
    group = 0
    for ann in anns:
        m = mask_of(ann) if masks else None
        b = bbox_of_mask(m) if m is not None else None
        gid = None
        if b is not None:
            group += 1
            gid = group
        x0, y0, x1, y1 = ann.box_xyxy
        rect: dict[str, Any] = {"label": names[ann.category_id], "points": [[x0, y0], [x1, y1]], "group_id": gid,
                                "description": "", "shape_type": "rectangle", "flags": {}, "mask": None}
        if ann.score is not None:
            rect["score"] = float(ann.score)
        shapes.append(rect)
        if b is not None:
            bx0, by0, bx1, by1 = b
            crop = m[by0:by1 + 1, bx0:bx1 + 1]
            shapes.append({"label": names[ann.category_id], "points": [[bx0, by0], [bx1, by1]], "group_id": gid,
                           "description": "", "shape_type": "mask", "flags": {},
                           "mask": base64.b64encode(png_bytes_from_mask(crop)).decode("ascii")})
    return {"version": LABELME_VERSION, "flags": {}, "shapes": shapes, "imagePath": image_path, "imageData": None,
            "imageHeight": image.height, "imageWidth": image.width}


# -- folders ------------------------------------------------------------------------------------------------------

def is_labelme_json(path: Path) -> bool:
    try:
        head = path.read_text(encoding="utf-8", errors="replace")[:200000]
    except OSError:
        return False
    return '"shapes"' in head and '"imagePath"' in head


def load_labelme(path: str | os.PathLike[str], *, check_images: bool = False,
                 notes: list[str] | None = None, progress: ProgressFn | None = None) -> Dataset:
    """Read a folder of LabelMe JSON files (searched recursively) or one LabelMe JSON file. `progress` wraps
    the per-file loop (see `core.progress`)."""
    p = Path(path)
    if p.is_file():
        root, files = p.parent, [p]
    else:
        root = p
        files = sorted(f for f in p.rglob("*.json") if f.is_file())
        if not files:
            raise InputError(p, "no LabelMe .json files found")
    cats = CategoryMap()
    images: list[ImageEntry] = []
    anns: list[Annotation] = []
    skipped: dict[str, int] = {}
    not_labelme = 0
    for jp in tracked(files, progress=progress, stage="reading labels"):
        data = read_json(jp)
        if not (isinstance(data, dict) and "shapes" in data):
            if len(files) == 1:
                raise InputError(jp, "not a LabelMe file: expected an object with a 'shapes' list")
            not_labelme += 1
            continue
        image_file = jp.parent / str(data.get("imagePath", "")).replace("\\", "/")
        size = None
        if not (isinstance(data.get("imageWidth"), int) and isinstance(data.get("imageHeight"), int)):
            if image_file.is_file():
                size = image_size_wh(image_file)
        image_id = len(images) + 1
        info, objs = labelme_to_annotations(data, source=jp, categories=cats, image_id=image_id,
                                            first_id=len(anns) + 1, size_wh=size, skipped=skipped)
        resolved = Path(os.path.normpath(image_file))
        if check_images and not resolved.is_file():
            raise InputError(jp, f"imagePath {info['imagePath']!r}: image file not found (looked for {resolved})")
        try:
            file_name = resolved.relative_to(Path(os.path.normpath(root))).as_posix()
        except ValueError:
            file_name = str(resolved.resolve())
        images.append(ImageEntry(id=image_id, file_name=file_name, width=info["width"], height=info["height"]))
        anns += objs
    if notes is not None:
        if skipped:
            notes.append("LabelMe shapes skipped (no box or mask): "
                         + ", ".join(f"{n} {k}" for k, n in sorted(skipped.items())))
        if not_labelme:
            notes.append(f"{not_labelme} .json files that are not LabelMe files ignored")
    if not images:
        raise InputError(p, "no LabelMe .json files found")
    return Dataset(images=images, annotations=anns, categories=cats.categories, root=root)


def save_labelme(ds: Dataset, out_dir: str | os.PathLike[str], *, images: str = "link",
                 masks: bool = True, progress: ProgressFn | None = None) -> SaveResult:
    """Write `out_dir/NAME.json` beside each image copy `out_dir/NAME.ext`. `progress` wraps the per-image
    loops (see `core.progress`)."""
    out = Path(out_dir)
    result = SaveResult(path=out, format="labelme", images=len(ds.images), annotations=len(ds.annotations))
    rel = output_names(ds)
    place_images(ds, out_dir=out, names=rel, mode=images, result=result, progress=progress)
    names = category_names(ds)
    by_image = ds.annotations_by_image()
    for im in tracked(ds.images, progress=progress, stage="writing labels"):
        r = PurePosixPath(rel[im.id])
        data = annotations_to_labelme(im, by_image.get(im.id, []), names=names, image_path=r.name, masks=masks)
        write_json(out / r.with_suffix(".json"), data, indent=2)
        result.files += 1
    result.notes += lost_notes(ds, fmt="LabelMe", scores=True, masks=masks)
    return result
