"""Label formats: COCO (canonical), YOLO, Pascal VOC, LabelMe, CVAT — one hub (`records.Dataset`), one module
per format (pure parse/serialize functions plus `load_*`/`save_*` that walk folders).

`detect_format(path)` tells which format a path holds, `load_dataset(path)` reads any of them and
`save_dataset(ds, out_dir, fmt=...)` writes one, copying or hard-linking the images so the output folder is
self-contained and reads back with `load_dataset`. Each format module's docstring says what it can and cannot
carry; `SaveResult.notes` says what a particular write dropped.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.io.formats._common import (
    IMAGE_MODES,
    SaveResult,
    check_images_exist,
    is_recording_frame,
    output_names,
    place_image,
    place_images,
    safe_relpath,
)
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Dataset

FORMATS = ("coco", "yolo", "voc", "labelme", "cvat")
COCO_FILE_NAME = "labels.json"

__all__ = ["FORMATS", "IMAGE_MODES", "SaveResult", "detect_format", "load_dataset", "save_dataset"]


def _json_kind(path: Path) -> str | None:
    """'coco', 'labelme', 'results' or None, from the start of a JSON file."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536).decode("utf-8", errors="replace")
    except OSError:
        return None
    stripped = head.lstrip()
    if stripped.startswith("["):
        return "results"
    if '"shapes"' in head and '"imagePath"' in head:
        return "labelme"
    if '"images"' in head:
        return "coco"
    if not stripped.startswith("{"):
        return None
    # a small file may keep its keys late; parse it
    if len(head) < 65536:
        try:
            data = json.loads(head)
        except json.JSONDecodeError:
            return None
        if isinstance(data, dict) and "images" in data:
            return "coco"
        if isinstance(data, dict) and "shapes" in data:
            return "labelme"
    return None


def _xml_root_tag(path: Path) -> str | None:
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096).decode("utf-8", errors="replace")
    except OSError:
        return None
    for tag in ("annotations", "annotation"):
        if f"<{tag}>" in head or f"<{tag} " in head:
            return tag
    return None


def detect_format(path: str | os.PathLike[str]) -> str:
    """The label format at `path`: 'coco', 'yolo', 'voc', 'labelme' or 'cvat'; InputError when it is none."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix == ".json":
            kind = _json_kind(p)
            if kind == "results":
                raise InputError(p, "is a COCO results list (no images); convert the predictions file "
                                 "(dataset form) instead, or pair it with its ground truth in `harvest evaluate`")
            if kind is None:
                raise InputError(p, "JSON that is neither a COCO dataset ('images') nor a LabelMe file ('shapes')")
            return kind
        if suffix == ".xml":
            tag = _xml_root_tag(p)
            if tag == "annotations":
                return "cvat"
            if tag == "annotation":
                return "voc"
            raise InputError(p, "XML that is neither CVAT (<annotations>) nor Pascal VOC (<annotation>)")
        if suffix in (".yaml", ".yml"):
            return "yolo"
        raise InputError(p, f"unknown label file type {suffix or '(no suffix)'}: expected a COCO/LabelMe .json, "
                         "a CVAT/VOC .xml, a YOLO data.yaml, or a dataset folder")
    from harvestcli.core.io.formats.cvat import find_cvat_xml
    from harvestcli.core.io.formats.yolo import find_yaml

    if find_yaml(p) is not None or ((p / "labels").is_dir() and (p / "images").is_dir()):
        return "yolo"
    if (p / "Annotations").is_dir():
        return "voc"
    if find_cvat_xml(p) is not None:
        return "cvat"
    jsons = sorted(p.glob("*.json"))
    kinds = {j: _json_kind(j) for j in jsons}
    if any(k == "labelme" for k in kinds.values()):
        return "labelme"
    cocos = [j for j, k in kinds.items() if k == "coco"]
    if len(cocos) == 1:
        return "coco"
    if len(cocos) > 1:
        raise InputError(p, f"holds several COCO files ({', '.join(j.name for j in cocos)}); pass one of them")
    xmls = sorted(p.glob("*.xml"))
    if xmls and _xml_root_tag(xmls[0]) == "annotation":
        return "voc"
    if any(f.suffix == ".txt" for f in p.iterdir() if f.is_file()) and (p / "classes.txt").is_file():
        return "yolo"
    if any(sorted(p.rglob("*.json"))) and any(_json_kind(j) == "labelme" for j in sorted(p.rglob("*.json"))[:50]):
        return "labelme"
    raise InputError(p, "cannot tell the label format: expected a COCO .json, a YOLO folder (data.yaml or "
                     "images/ + labels/), a VOC folder (Annotations/), a folder of LabelMe .json files, or a "
                     "CVAT annotations.xml")


def _coco_file(p: Path) -> Path:
    if p.is_file():
        return p
    cocos = [j for j in sorted(p.glob("*.json")) if _json_kind(j) == "coco"]
    if len(cocos) != 1:
        raise InputError(p, "expected exactly one COCO .json in the folder")
    return cocos[0]


def load_dataset(path: str | os.PathLike[str], *, fmt: str | None = None, check_images: bool = False,
                 notes: list[str] | None = None, progress: ProgressFn | None = None,
                 images_dir: str | os.PathLike[str] | None = None) -> Dataset:
    """Read a dataset in any supported format (auto-detected unless `fmt` is given). `images_dir` (`--images
    DIR`) is where the image files are looked up first. With `check_images`, missing image files are an
    InputError naming the label file, how many are missing and the folders searched (for COCO, so is an image
    whose declared width/height is not its file's); a recording's frames (no image file) pass. `progress` wraps
    the per-image loops (see `core.progress`)."""
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if images_dir is not None and not Path(images_dir).is_dir():
        raise InputError(images_dir, "no such folder (--images wants the folder holding the image files)")
    kind = fmt or detect_format(p)
    ds = _load(p, kind, check_images=check_images and images_dir is None, notes=notes, progress=progress)
    if images_dir is not None:
        from harvestcli.core.io.formats.coco import set_image_dir

        set_image_dir(ds, images_dir)
        if check_images:
            check_images_exist(ds, label_file=p, sizes=kind == "coco", progress=progress, allow_recording_frames=True)
    return ds


def _load(p: Path, kind: str, *, check_images: bool, notes: list[str] | None,
          progress: ProgressFn | None) -> Dataset:
    if kind == "coco":
        from harvestcli.core.io.formats.coco import load_coco

        f = _coco_file(p)
        ds = load_coco(f)
        if check_images:
            # the boxes are in the declared sizes' pixels
            check_images_exist(ds, label_file=f, sizes=True, progress=progress, allow_recording_frames=True)
        return ds
    if kind == "yolo":
        from harvestcli.core.io.formats.yolo import load_yolo

        return load_yolo(p, notes=notes, progress=progress)  # YOLO reads every image (for its size) anyway
    if kind == "voc":
        from harvestcli.core.io.formats.voc import load_voc

        return load_voc(p, check_images=check_images, notes=notes, progress=progress)
    if kind == "labelme":
        from harvestcli.core.io.formats.labelme import load_labelme

        return load_labelme(p, check_images=check_images, notes=notes, progress=progress)
    if kind == "cvat":
        from harvestcli.core.io.formats.cvat import load_cvat

        return load_cvat(p, check_images=check_images, notes=notes, progress=progress)
    raise UsageError(f"unknown label format {kind!r}; choose one of {', '.join(FORMATS)}")


def _without_masks(ds: Dataset) -> Dataset:
    anns = [replace(a, rle=None) if a.rle is not None else a for a in ds.annotations]
    return Dataset(images=ds.images, annotations=anns, categories=ds.categories, info=ds.info, root=ds.root)


def save_coco_folder(ds: Dataset, out_dir: Path, *, images: str = "link",
                     progress: ProgressFn | None = None) -> SaveResult:
    """`out_dir/labels.json` with the images beside it at their `file_name` (renamed only when not file-safe).
    `progress` wraps the per-image loops (see `core.progress`)."""
    from harvestcli.core.io.formats.coco import save_coco, without_image_root

    result = SaveResult(path=out_dir / COCO_FILE_NAME, format="coco", images=len(ds.images),
                        annotations=len(ds.annotations))
    out_ds = ds
    if images != "none":
        rel = output_names(ds)
        place_images(ds, out_dir=out_dir, names=rel, mode=images, result=result, progress=progress)
        new_images = []
        with_semantic = any(isinstance(im.extra.get("semantic_file"), str) for im in ds.images)
        for im in tracked(ds.images, progress=progress if with_semantic else None, stage="semantic masks"):
            extra = dict(im.extra)
            sem = extra.get("semantic_file")
            if isinstance(sem, str) and ds.root is not None:
                src = ds.root / sem
                if src.is_file():
                    sem_rel = safe_relpath(sem)
                    place_image(src, out_dir / sem_rel, mode=images, result=result)
                    extra["semantic_file"] = sem_rel
                else:
                    extra.pop("semantic_file")
                    result.notes.append(f"semantic_file {sem!r} of {im.file_name!r} not found; dropped")
            if is_recording_frame(im) and not (out_dir / rel[im.id]).is_file():
                rel[im.id] = im.file_name  # no image file to place: keeps its key
            new_images.append(replace(im, file_name=rel[im.id], extra=extra))
        renamed = sum(im.file_name != rel[im.id] for im in ds.images)
        if renamed:
            result.notes.append(f"{renamed} image file names were not file-safe and were renamed")
        out_ds = Dataset(images=new_images, annotations=ds.annotations, categories=ds.categories,
                         info=without_image_root(ds.info), root=out_dir)  # the images now lie beside the JSON
    save_coco(out_dir / COCO_FILE_NAME, out_ds)
    result.files += 1
    return result


def save_dataset(ds: Dataset, out_dir: str | os.PathLike[str], *, fmt: str, images: str = "link",
                 masks: bool = True, progress: ProgressFn | None = None) -> SaveResult:
    """Write `ds` as `fmt` into `out_dir`. `images`: 'link' (hard-link when possible, else copy), 'copy', or
    'none' (labels only). `masks=False` drops instance masks (YOLO then writes boxes, not polygons).
    `progress(items, total, stage)` wraps each per-image loop (placing the images, writing the label files) so
    a caller can show progress (see `core.progress`); core itself prints nothing."""
    if fmt not in FORMATS:
        raise UsageError(f"unknown label format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if images not in IMAGE_MODES:
        raise UsageError(f"images must be one of {', '.join(IMAGE_MODES)}, got {images!r}")
    out = Path(out_dir)
    n_masks = sum(a.rle is not None for a in ds.annotations)
    src = ds if masks else _without_masks(ds)
    if fmt == "coco":
        result = save_coco_folder(src, out, images=images, progress=progress)
    elif fmt == "yolo":
        from harvestcli.core.io.formats.yolo import save_yolo

        result = save_yolo(src, out, images=images, segments=None if masks else False, progress=progress)
    elif fmt == "voc":
        from harvestcli.core.io.formats.voc import save_voc

        result = save_voc(src, out, images=images, masks=masks, progress=progress)
    elif fmt == "labelme":
        from harvestcli.core.io.formats.labelme import save_labelme

        result = save_labelme(src, out, images=images, masks=masks, progress=progress)
    else:
        from harvestcli.core.io.formats.cvat import save_cvat

        result = save_cvat(src, out, images=images, masks=masks, progress=progress)
    if not masks and n_masks:
        result.notes.append(f"{n_masks} masks dropped (masks=False)")
    return result
