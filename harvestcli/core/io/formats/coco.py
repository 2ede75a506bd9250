"""COCO JSON: the canonical annotation and prediction format (SPEC §2), with RLE masks via pycocotools.

`load_coco` validates every entry and names the file, the entry index and the problem on bad input.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.atomic import write_json
from harvestcli.core.errors import InputError
from harvestcli.core.io.documents import load_document
from harvestcli.core.records import CATEGORIES, Annotation, Dataset, ImageEntry

_IMAGE_KEYS = {"id", "file_name", "width", "height"}
_ANN_KEYS = {"id", "image_id", "category_id", "bbox", "score", "segmentation", "iscrowd"}


# -- masks --------------------------------------------------------------------------------------------------------

def rle_from_mask(mask: np.ndarray) -> dict[str, Any]:
    """(H, W) bool/uint8 mask → COCO compressed RLE {'size': [h, w], 'counts': str}."""
    from pycocotools import mask as mask_utils

    m = np.asfortranarray(mask.astype(np.uint8))
    rle = mask_utils.encode(m)
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def mask_from_rle(rle: dict[str, Any]) -> np.ndarray:
    """COCO RLE (compressed string or uncompressed list counts) → (H, W) bool mask."""
    from pycocotools import mask as mask_utils

    r = _compressed(rle)
    return mask_utils.decode(r).astype(bool)


def _compressed(rle: dict[str, Any]) -> dict[str, Any]:
    from pycocotools import mask as mask_utils

    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, list):
        return mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)
    return {"size": [h, w], "counts": counts.encode("ascii") if isinstance(counts, str) else counts}


def rle_from_polygons(polygons: list[list[float]], *, height: int, width: int) -> dict[str, Any]:
    from pycocotools import mask as mask_utils

    rles = mask_utils.frPyObjects(polygons, height, width)
    rle = mask_utils.merge(rles)
    return {"size": [int(rle["size"][0]), int(rle["size"][1])], "counts": rle["counts"].decode("ascii")}


def rle_area(rle: dict[str, Any]) -> float:
    from pycocotools import mask as mask_utils

    return float(mask_utils.area(_compressed(rle)))


IMAGE_ROOT_KEY = "image_root"  # in the top-level "info" object: where file_names are relative to


def recorded_image_root(info: Any) -> str | None:
    """A COCO file's recorded image folder (`info.image_root`, relative to the JSON's folder or absolute), from
    its top-level keys (`Dataset.info`), or None."""
    inner = info.get("info") if isinstance(info, dict) else None
    value = inner.get(IMAGE_ROOT_KEY) if isinstance(inner, dict) else None
    return value if isinstance(value, str) and value else None


def image_search_dirs(root: Path | None, info: Any = None) -> list[Path]:
    """The folders a COCO file's `file_name`s are looked up in, in order: the recorded `info.image_root` (and its
    `images/`), then the JSON's folder and its `images/` sub-folder (the common layout of `annotations.json`
    beside `images/`). The same rule for every reader (SPEC §1, §2)."""
    base = Path(root) if root is not None else Path(".")
    dirs: list[Path] = []
    recorded = recorded_image_root(info)
    if recorded is not None:
        dirs += [base / recorded, base / recorded / "images"]
    dirs += [base, base / "images"]
    out: list[Path] = []
    for d in dirs:
        if d not in out:
            out.append(d)
    return out


def resolve_image_file(root: Path | None, file_name: str, info: Any = None) -> Path:
    """Where a COCO `file_name` lives: in the first of `image_search_dirs(root, info)` that holds it; a name with
    Windows `\\` separators is also looked up with `/`. Returns the first that exists, else the first form."""
    dirs = image_search_dirs(root, info)
    names = [file_name] + ([file_name.replace("\\", "/")] if "\\" in file_name else [])
    for name in names:
        for d in dirs:
            cand = d / name
            if cand.exists():
                return cand
    return dirs[0] / file_name


def dataset_image_dir(ds: Dataset) -> Path | None:
    """The folder `ds`'s file_names are relative to: its recorded `info.image_root`, else its root."""
    recorded = recorded_image_root(ds.info)
    if recorded is not None:
        return (ds.root if ds.root is not None else Path(".")) / recorded
    return ds.root


def set_image_dir(ds: Dataset, image_dir: str | os.PathLike[str]) -> None:
    """Make `image_dir` the folder `ds`'s file_names are looked up in first (`--images DIR`)."""
    inner = ds.info.get("info")
    ds.info = {**ds.info, "info": {**(inner if isinstance(inner, dict) else {}),
                                   IMAGE_ROOT_KEY: str(Path(image_dir).resolve())}}


def without_image_root(info: dict[str, Any]) -> dict[str, Any]:
    """Top-level keys with no recorded image root (for a copy whose images lie beside its JSON)."""
    inner = info.get("info")
    if not isinstance(inner, dict) or IMAGE_ROOT_KEY not in inner:
        return info
    rest = {k: v for k, v in inner.items() if k != IMAGE_ROOT_KEY}
    return {**{k: v for k, v in info.items() if k != "info"}, **({"info": rest} if rest else {})}


def with_image_root(data: dict[str, Any], image_dir: Path | None, json_path: Path) -> dict[str, Any]:
    """`data` (a COCO dict to be written at `json_path`) with `info.image_root` = `image_dir` relative to the
    JSON's folder (absolute when no relative path leads there, e.g. another drive); none when the images lie
    beside the JSON, or `image_dir` is None (a recording's frames: no image files)."""
    data = without_image_root(data)
    if image_dir is None:
        return data
    try:
        rel = os.path.relpath(Path(image_dir).resolve(), Path(json_path).parent.resolve())
    except ValueError:  # another drive
        rel = str(Path(image_dir).resolve())
    if rel == ".":
        return data
    inner = data.get("info")
    out = dict(data)
    out["info"] = {**(inner if isinstance(inner, dict) else {}), IMAGE_ROOT_KEY: Path(rel).as_posix()}
    return out


# -- reading ------------------------------------------------------------------------------------------------------

def _num(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _int(value: Any) -> bool:
    """An integer, or a float with an integral value (1.0); not a string, bool, NaN or infinity."""
    return _num(value) and math.isfinite(value) and int(value) == value


def _check_ids(obj: dict[str, Any], keys: tuple[str, ...], *, where: str, path: Path) -> None:
    for key in keys:
        if key in obj and not _int(obj[key]):
            raise InputError(path, f"{where}: {key!r} must be an integer, got {obj[key]!r}")


def _parse_image(i: int, im: Any, path: Path) -> ImageEntry:
    where = f"images[{i}]"
    if not isinstance(im, dict):
        raise InputError(path, f"{where}: expected an object, got {type(im).__name__}")
    for key in ("id", "file_name", "width", "height"):
        if key not in im:
            raise InputError(path, f"{where}: missing key '{key}'")
    _check_ids(im, ("id",), where=where, path=path)
    if not isinstance(im["file_name"], str) or not im["file_name"]:
        raise InputError(path, f"{where}: 'file_name' must be a non-empty string")
    for key in ("width", "height"):
        if not _int(im[key]) or im[key] <= 0:
            raise InputError(path, f"{where}: '{key}' must be a positive integer, got {im[key]!r}")
    extra = {k: v for k, v in im.items() if k not in _IMAGE_KEYS}
    return ImageEntry(id=int(im["id"]), file_name=im["file_name"], width=int(im["width"]), height=int(im["height"]),
                      extra=extra)


def _parse_segmentation(seg: Any, *, where: str, path: Path, image: ImageEntry | None) -> dict[str, Any] | None:
    if seg is None or seg == []:
        return None
    if isinstance(seg, dict):
        if "size" not in seg or "counts" not in seg:
            raise InputError(path, f"{where}: RLE segmentation needs 'size' and 'counts'")
        size = seg["size"]
        if not (isinstance(size, list) and len(size) == 2 and all(_num(v) for v in size)):
            raise InputError(path, f"{where}: RLE 'size' must be [height, width], got {size!r}")
        if image is not None and [int(size[0]), int(size[1])] != [image.height, image.width]:
            raise InputError(
                path,
                f"{where}: mask size {int(size[1])}x{int(size[0])} differs from image "
                f"{image.file_name!r} ({image.width}x{image.height})",
            )
        counts = seg["counts"]
        if isinstance(counts, list):
            if sum(int(c) for c in counts) != int(size[0]) * int(size[1]):
                raise InputError(path, f"{where}: uncompressed RLE counts do not add up to height*width")
            return rle_from_counts(counts, height=int(size[0]), width=int(size[1]))
        if not isinstance(counts, str):
            raise InputError(path, f"{where}: RLE 'counts' must be a string or a list")
        runs = _compressed_runs(counts)
        if runs is None or any(r < 0 for r in runs) or sum(runs) != int(size[0]) * int(size[1]):
            raise InputError(path, f"{where}: RLE 'counts' is not a valid compressed RLE of a "
                             f"{int(size[1])}x{int(size[0])} mask")
        return {"size": [int(size[0]), int(size[1])], "counts": counts}
    if isinstance(seg, list):
        if image is None:
            raise InputError(path, f"{where}: polygon segmentation needs its image's size")
        polys = seg if seg and isinstance(seg[0], list) else [seg]
        for poly in polys:
            if len(poly) < 6 or len(poly) % 2 or not all(_num(v) for v in poly):
                raise InputError(path, f"{where}: a polygon needs an even number (>= 6) of coordinates")
        return rle_from_polygons(polys, height=image.height, width=image.width)
    raise InputError(path, f"{where}: 'segmentation' must be an RLE object or a list of polygons")


def _compressed_runs(text: str) -> list[int] | None:
    """The run lengths of COCO's compressed RLE string (the format of its MaskApi rleFrString: 5 bits per
    character from '0', a continuation bit, a sign bit on the last, each run after the second a difference to
    the run two before), or None where the string is malformed. pycocotools decodes without checking, and fails
    later with an error naming no file; this check names it at load."""
    runs: list[int] = []
    p, n = 0, len(text)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                return None  # a value cut off
            c = ord(text[p]) - 48
            if not 0 <= c < 64:
                return None
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(runs) > 2:
            x += runs[-2]
        runs.append(x)
    return runs


def rle_from_counts(counts: list[int], *, height: int, width: int) -> dict[str, Any]:
    from pycocotools import mask as mask_utils

    rle = mask_utils.frPyObjects({"size": [height, width], "counts": counts}, height, width)
    return {"size": [height, width], "counts": rle["counts"].decode("ascii")}


def _check_box_on_image(box: list[float], image: ImageEntry, *, where: str, path: Path) -> None:
    """A box must meet its image, and may stick out past an edge by at most the image's own size (a fruit cut by
    the border, a detector's box past it): a box far off the image, or one of absurd size ([0, 0, 1e308, 1e308]),
    would otherwise be clipped into an empty or a whole-image box by the writers, or reach training as inf."""
    x, y, w, h = (float(v) for v in box)
    W, H = image.width, image.height
    if x > W or y > H or x + w < 0 or y + h < 0:
        raise InputError(path, f"{where}: box {box!r} lies outside its image {image.file_name!r} ({W}x{H})")
    if x < -W or y < -H or x + w > 2 * W or y + h > 2 * H:
        raise InputError(path, f"{where}: box {box!r} reaches more than the image's size past the edge of "
                         f"{image.file_name!r} ({W}x{H})")


def _parse_annotation(i: int, ann: Any, *, path: Path, images: dict[int, ImageEntry], category_ids: set[int],
                      auto_id: int, need_image: bool = True) -> Annotation:
    where = f"annotations[{i}]"
    if not isinstance(ann, dict):
        raise InputError(path, f"{where}: expected an object, got {type(ann).__name__}")
    for key in ("image_id", "category_id", "bbox"):
        if key not in ann:
            raise InputError(path, f"{where}: missing key '{key}'")
    _check_ids(ann, ("id", "image_id", "category_id"), where=where, path=path)
    image = images.get(ann["image_id"])
    if need_image and image is None:
        raise InputError(path, f"{where}: image_id {ann['image_id']!r} is not in 'images'")
    if category_ids and ann["category_id"] not in category_ids:
        raise InputError(path, f"{where}: category_id {ann['category_id']!r} is not among the categories "
                         f"{sorted(category_ids)}")
    box = ann["bbox"]
    if not (isinstance(box, list) and len(box) == 4 and all(_num(v) for v in box)):
        raise InputError(path, f"{where}: 'bbox' must be [x, y, w, h], got {box!r}")
    if not all(math.isfinite(v) for v in box):
        raise InputError(path, f"{where}: 'bbox' holds a non-finite value {box!r}")
    if box[2] < 0 or box[3] < 0:
        raise InputError(path, f"{where}: box has negative size {box[2]}x{box[3]}")
    if image is not None:
        _check_box_on_image(box, image, where=where, path=path)
    score = ann.get("score")
    if score is not None and (not _num(score) or not math.isfinite(score)):
        raise InputError(path, f"{where}: 'score' must be a finite number, got {score!r}")
    rle = _parse_segmentation(ann.get("segmentation"), where=where, path=path, image=image)
    extra = {k: v for k, v in ann.items() if k not in _ANN_KEYS}
    return Annotation(
        id=int(ann.get("id", auto_id)), image_id=int(ann["image_id"]), category_id=int(ann["category_id"]),
        bbox_xywh=tuple(box), score=score, rle=rle, iscrowd=int(ann.get("iscrowd", 0) or 0), extra=extra,
    )


def read_json(path: str | os.PathLike[str]) -> Any:
    """Parse a JSON file, InputError naming the file, line and column on malformed input."""
    return load_document(path, syntax="json", folder="is a folder, expected a JSON file")


def dataset_from_dict(data: Any, *, path: Path) -> Dataset:
    if not isinstance(data, dict):
        raise InputError(path, "not a COCO dataset: expected an object with 'images' and 'annotations'")
    if "images" not in data:
        raise InputError(path, "not a COCO dataset: missing key 'images'")
    if not isinstance(data["images"], list):
        raise InputError(path, "'images' must be a list")
    anns = data.get("annotations", [])
    if not isinstance(anns, list):
        raise InputError(path, "'annotations' must be a list")
    images = [_parse_image(i, im, path) for i, im in enumerate(data["images"])]
    by_id: dict[int, ImageEntry] = {}
    for i, im in enumerate(images):
        if im.id in by_id:
            raise InputError(path, f"images[{i}]: duplicate image id {im.id}")
        by_id[im.id] = im
    cats = data.get("categories")
    if cats is None or cats == []:  # none given: SPEC's (1 apple, 2 branch)
        categories = [dict(c) for c in CATEGORIES]
    else:
        if not isinstance(cats, list) or not all(isinstance(c, dict) and "id" in c for c in cats):
            raise InputError(path, "'categories' must be a list of objects with 'id'")
        for i, c in enumerate(cats):
            _check_ids(c, ("id",), where=f"categories[{i}]", path=path)
        categories = cats
    category_ids = {c["id"] for c in categories}
    annotations = [
        _parse_annotation(i, a, path=path, images=by_id, category_ids=category_ids, auto_id=i + 1)
        for i, a in enumerate(anns)
    ]
    info = {k: v for k, v in data.items() if k not in ("images", "annotations", "categories")}
    return Dataset(images=images, annotations=annotations, categories=categories, info=info, root=path.parent)


def load_coco(path: str | os.PathLike[str]) -> Dataset:
    """Read and validate a COCO dataset-form JSON file."""
    p = Path(path)
    return dataset_from_dict(read_json(p), path=p)


def results_to_dataset(results: Any, *, gt: Dataset, path: Path, ignore_extra: bool = False) -> Dataset:
    """A COCO results list `[{image_id, category_id, bbox, score, segmentation?}]` → Dataset with GT's images.

    With `ignore_extra`, entries whose image_id is not among GT's images are skipped instead of rejected.
    """
    if not isinstance(results, list):
        raise InputError(path, "a COCO results file must be a list of detections")
    by_id = {im.id: im for im in gt.images}
    category_ids = {c["id"] for c in gt.categories}
    anns = []
    for i, r in enumerate(results):
        if isinstance(r, dict) and "score" not in r:
            raise InputError(path, f"[{i}]: missing key 'score'")
        if ignore_extra and isinstance(r, dict) and r.get("image_id") not in by_id:
            continue
        anns.append(_parse_annotation(i, r, path=path, images=by_id, category_ids=category_ids, auto_id=i + 1))
    return Dataset(images=list(gt.images), annotations=anns, categories=list(gt.categories), root=gt.root)


# -- writing ------------------------------------------------------------------------------------------------------

def image_to_dict(im: ImageEntry) -> dict[str, Any]:
    return {"id": im.id, "file_name": im.file_name, "width": im.width, "height": im.height, **dict(im.extra)}


def annotation_to_dict(ann: Annotation) -> dict[str, Any]:
    out: dict[str, Any] = {
        "id": ann.id, "image_id": ann.image_id, "category_id": ann.category_id,
        "bbox": [float(v) for v in ann.bbox_xywh],
        "area": float(ann.extra.get("area", rle_area(ann.rle) if ann.rle else ann.bbox_xywh[2] * ann.bbox_xywh[3])),
        "iscrowd": ann.iscrowd,
    }
    if ann.rle is not None:
        counts = ann.rle["counts"]
        out["segmentation"] = {"size": list(ann.rle["size"]),
                               "counts": counts.decode("ascii") if isinstance(counts, bytes) else counts}
    if ann.score is not None:
        out["score"] = float(ann.score)
    out.update({k: v for k, v in ann.extra.items() if k != "area"})
    return out


def dataset_to_dict(ds: Dataset) -> dict[str, Any]:
    out: dict[str, Any] = dict(ds.info)
    out["images"] = [image_to_dict(im) for im in ds.images]
    out["annotations"] = [annotation_to_dict(a) for a in ds.annotations]
    out["categories"] = [dict(c) for c in ds.categories]
    return out


def save_coco(path: str | os.PathLike[str], ds: Dataset) -> None:
    """Write a dataset-form COCO JSON atomically, recording where its images are (`info.image_root`, relative to
    `path`'s folder) when that is not `path`'s folder, so every reader finds them (see `image_search_dirs`)."""
    image_dir = dataset_image_dir(ds)
    data = dataset_to_dict(ds)
    if image_dir is not None or recorded_image_root(ds.info) is not None:
        data = with_image_root(data, image_dir, Path(path))
    write_json(path, data)
