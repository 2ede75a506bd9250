"""Pascal VOC XML, as LabelImg reads and writes it: `Annotations/NAME.xml` per image in `JPEGImages/`.

Coordinates are those of LabelImg and CVAT/Datumaro: `xmin = x`, `xmax = x + w` in continuous pixel
coordinates (no 1-based shift). Fractional values are written with 6 decimals (LabelImg opens them; it
truncates to whole pixels for display), integral ones as integers.

What the format carries, as written and read here:
- Boxes: exact to 1e-6 px. `<difficult>`, `<truncated>` and `<occluded>` round-trip through the annotation's
  `extra`.
- Scores: as `<score>` inside `<object>`; LabelImg ignores elements it does not know, so this is harmless
  (LabelImg drops it when it saves the file again).
- Instance masks: `SegmentationObject/NAME.png`, a palette PNG whose index k marks the k-th `<object>` of the
  XML (0 background, 255 VOC's "void"), plus `SegmentationClass/NAME.png` (index = category id: 1 apple,
  2 branch). Bit-exact when the masks of an image do not overlap and it has at most 254 objects. Where masks
  overlap, a pixel can belong to one object only: it goes to the later object and the earlier one loses it
  (the writer counts those pixels in its notes). An empty mask reads back as no mask.
- Not carried: iscrowd, other annotation/image extra fields, image and annotation ids (reading numbers them
  1.. in file order).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from harvestcli.core.atomic import write_bytes, write_text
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
    parse_xml,
    place_images,
)
from harvestcli.core.io.formats.coco import rle_from_mask
from harvestcli.core.io.formats.masks import mask_of
from harvestcli.core.progress import ProgressFn, tracked
from harvestcli.core.records import Annotation, Dataset, ImageEntry

_FLAGS = ("truncated", "difficult", "occluded")
MAX_OBJECTS_IN_PNG = 254


def voc_colormap(n: int = 256) -> np.ndarray:
    """The Pascal VOC palette, (n, 3) uint8 (index 255 → (224, 224, 192))."""
    cmap = np.zeros((n, 3), dtype=np.uint8)
    for i in range(n):
        r = g = b = 0
        c = i
        for j in range(8):
            r |= ((c >> 0) & 1) << (7 - j)
            g |= ((c >> 1) & 1) << (7 - j)
            b |= ((c >> 2) & 1) << (7 - j)
            c >>= 3
        cmap[i] = (r, g, b)
    return cmap


# -- pure conversions ---------------------------------------------------------------------------------------------

def _text(el: ET.Element | None) -> str | None:
    return None if el is None or el.text is None else el.text.strip()


def voc_xml_to_annotations(
    text: str | bytes, *, source: object, categories: CategoryMap, image_id: int = 1, first_id: int = 1
) -> tuple[dict[str, Any], list[Annotation]]:
    """Parse one VOC XML. Returns ({'filename', 'folder', 'path', 'width', 'height', 'segmented'}, annotations);
    width/height are None when `<size>` is absent or zero."""
    root = parse_xml(text, source=source)
    if root.tag != "annotation":
        raise InputError(source, f"not a Pascal VOC file: root element is <{root.tag}>, expected <annotation>")
    filename = _text(root.find("filename"))
    if not filename:
        raise InputError(source, "missing <filename>")
    size = root.find("size")
    width = height = None
    if size is not None:
        try:
            width = int(float(_text(size.find("width")) or 0)) or None
            height = int(float(_text(size.find("height")) or 0)) or None
        except ValueError:
            raise InputError(source, "<size> width/height must be numbers") from None
    info = {"filename": filename, "folder": _text(root.find("folder")), "path": _text(root.find("path")),
            "width": width, "height": height, "segmented": _text(root.find("segmented")) == "1"}
    anns: list[Annotation] = []
    for k, obj in enumerate(root.findall("object"), start=1):
        where = f"object {k}"
        name = _text(obj.find("name"))
        if not name:
            raise InputError(source, f"{where}: missing <name>")
        bnd = obj.find("bndbox")
        if bnd is None:
            raise InputError(source, f"{where}: missing <bndbox>")
        vals = {}
        for key in ("xmin", "ymin", "xmax", "ymax"):
            t = _text(bnd.find(key))
            if t is None:
                raise InputError(source, f"{where}: <bndbox> lacks <{key}>")
            try:
                vals[key] = float(t)
            except ValueError:
                raise InputError(source, f"{where}: <{key}> {t!r} is not a number") from None
        if vals["xmax"] < vals["xmin"] or vals["ymax"] < vals["ymin"]:
            raise InputError(source, f"{where}: box has xmax < xmin or ymax < ymin ({vals})")
        extra: dict[str, Any] = {}
        for flag in _FLAGS:
            t = _text(obj.find(flag))
            if t not in (None, "", "0"):
                try:
                    extra[flag] = int(float(t))
                except ValueError:
                    extra[flag] = t
        score = None
        st = _text(obj.find("score"))
        if st is not None:
            try:
                score = float(st)
            except ValueError:
                raise InputError(source, f"{where}: <score> {st!r} is not a number") from None
        box = (vals["xmin"], vals["ymin"], vals["xmax"] - vals["xmin"], vals["ymax"] - vals["ymin"])
        anns.append(Annotation(id=first_id + len(anns), image_id=image_id, category_id=categories.id_for(name),
                               bbox_xywh=box, score=score, extra=extra))
    return info, anns


def annotations_to_voc_xml(
    image: ImageEntry, anns: Sequence[Annotation], *, names: Mapping[int, str], filename: str,
    folder: str = "JPEGImages", segmented: bool = False,
) -> str:
    root = ET.Element("annotation")
    ET.SubElement(root, "folder").text = folder
    ET.SubElement(root, "filename").text = filename
    src = ET.SubElement(root, "source")
    ET.SubElement(src, "database").text = "harvestcli"
    size = ET.SubElement(root, "size")
    ET.SubElement(size, "width").text = str(image.width)
    ET.SubElement(size, "height").text = str(image.height)
    ET.SubElement(size, "depth").text = "3"
    ET.SubElement(root, "segmented").text = "1" if segmented else "0"
    for ann in anns:
        obj = ET.SubElement(root, "object")
        ET.SubElement(obj, "name").text = names[ann.category_id]
        ET.SubElement(obj, "pose").text = "Unspecified"
        ET.SubElement(obj, "truncated").text = str(ann.extra.get("truncated", 0))
        ET.SubElement(obj, "difficult").text = str(ann.extra.get("difficult", 0))
        if "occluded" in ann.extra:
            ET.SubElement(obj, "occluded").text = str(ann.extra["occluded"])
        if ann.score is not None:
            ET.SubElement(obj, "score").text = repr(float(ann.score))
        x0, y0, x1, y1 = ann.box_xyxy
        bnd = ET.SubElement(obj, "bndbox")
        for key, v in (("xmin", x0), ("ymin", y0), ("xmax", x1), ("ymax", y1)):
            ET.SubElement(bnd, key).text = fmt_num(v)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"


def object_index_png(index: np.ndarray) -> bytes:
    """(H, W) uint8 indices → palette PNG bytes with the VOC colours."""
    import io

    from PIL import Image

    img = Image.fromarray(np.asarray(index, dtype=np.uint8), mode="P")
    img.putpalette(voc_colormap().ravel().tolist())
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def object_index_from_png(data: bytes, *, source: object) -> np.ndarray:
    """Palette (or grey) PNG → (H, W) uint8 indices; an RGB PNG is read through the VOC palette."""
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            mode = img.mode
            arr = np.asarray(img)
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise InputError(source, f"not a readable PNG ({err})") from None
    if mode in ("P", "L"):
        return arr.astype(np.uint8)
    if mode in ("RGB", "RGBA"):
        cmap = voc_colormap()
        lut = {tuple(c): i for i, c in enumerate(cmap.tolist())}
        flat = arr[..., :3].reshape(-1, 3)
        colours, inverse = np.unique(flat, axis=0, return_inverse=True)
        idx = []
        for c in colours.tolist():
            if tuple(c) not in lut:
                raise InputError(source, f"colour {tuple(c)} is not in the VOC palette")
            idx.append(lut[tuple(c)])
        return np.asarray(idx, dtype=np.uint8)[inverse.ravel()].reshape(arr.shape[:2])
    raise InputError(source, f"object PNG must be a palette or grey image, got mode {mode}")


def masks_to_index(masks: Sequence[np.ndarray | None], *, height: int, width: int) -> tuple[np.ndarray, int, int]:
    """Object masks in XML order → (index image, overlapping pixels reassigned, objects beyond 254 dropped)."""
    index = np.zeros((height, width), dtype=np.uint8)
    overlap = dropped = 0
    for k, m in enumerate(masks, start=1):
        if m is None:
            continue
        if k > MAX_OBJECTS_IN_PNG:
            dropped += 1
            continue
        overlap += int(np.count_nonzero(m & (index > 0)))
        index[m] = k
    return index, overlap, dropped


# -- folders ------------------------------------------------------------------------------------------------------

def _xml_files(p: Path) -> tuple[Path, list[Path]]:
    """(VOC root, XML files)."""
    if p.is_file():
        return (p.parent.parent if p.parent.name == "Annotations" else p.parent), [p]
    ann_dir = p / "Annotations" if (p / "Annotations").is_dir() else p
    files = sorted(ann_dir.rglob("*.xml"))
    if not files:
        raise InputError(p, "no VOC .xml files found (expected Annotations/*.xml)")
    return (p if ann_dir != p else p), files


def load_voc(path: str | os.PathLike[str], *, check_images: bool = False, notes: list[str] | None = None,
             progress: ProgressFn | None = None) -> Dataset:
    """Read a VOC folder (`Annotations/`, `JPEGImages/`, optional `SegmentationObject/`), a folder of VOC XML
    files, or one XML file. `progress` wraps the per-image loop (see `core.progress`)."""
    p = Path(path)
    voc_root, files = _xml_files(p)
    ann_dir = files[0].parent if p.is_file() else (voc_root / "Annotations" if (voc_root / "Annotations").is_dir()
                                                   else voc_root)
    img_dir = voc_root / "JPEGImages" if (voc_root / "JPEGImages").is_dir() else voc_root
    seg_dir = voc_root / "SegmentationObject"
    cats = CategoryMap()
    images: list[ImageEntry] = []
    anns: list[Annotation] = []
    for xml_path in tracked(files, progress=progress, stage="reading labels"):
        image_id = len(images) + 1
        info, objs = voc_xml_to_annotations(read_text(xml_path).encode("utf-8"), source=xml_path, categories=cats,
                                            image_id=image_id, first_id=len(anns) + 1)
        rel_dir = xml_path.parent.relative_to(ann_dir).as_posix() if xml_path.parent != ann_dir else ""
        base = PurePosixPath(info["filename"]).name
        file_name = f"{rel_dir}/{base}" if rel_dir else base
        candidates = [img_dir / file_name, xml_path.parent / base]
        if info["path"]:
            candidates.append(Path(info["path"]))
        found = next((c for c in candidates if c.is_file()), None)
        if found is not None and found != img_dir / file_name:
            file_name = str(found.resolve())
        if check_images and found is None:
            raise InputError(xml_path, f"image file {info['filename']!r} not found (looked for {candidates[0]})")
        width, height = info["width"], info["height"]
        if width is None or height is None:
            if found is None:
                raise InputError(xml_path, "no <size> and the image file is not there to read it from")
            width, height = image_size_wh(found)
        im = ImageEntry(id=image_id, file_name=file_name, width=width, height=height)
        images.append(im)
        stem = (Path(rel_dir) / Path(base).stem) if rel_dir else Path(Path(base).stem)
        png = seg_dir / stem.with_suffix(".png")
        if png.is_file():
            index = object_index_from_png(png.read_bytes(), source=png)
            if index.shape != (height, width):
                raise InputError(png, f"is {index.shape[1]}x{index.shape[0]} but the image is {width}x{height}")
            rebuilt = []
            for k, a in enumerate(objs, start=1):
                m = index == k
                if k <= MAX_OBJECTS_IN_PNG and m.any():
                    a = Annotation(id=a.id, image_id=a.image_id, category_id=a.category_id, bbox_xywh=a.bbox_xywh,
                                   score=a.score, rle=rle_from_mask(m), extra=a.extra)
                rebuilt.append(a)
            objs = rebuilt
        elif info["segmented"] and notes is not None:
            notes.append(f"{xml_path}: <segmented>1 but {png} is missing; boxes only")
        anns += objs
    return Dataset(images=images, annotations=anns, categories=cats.categories, root=img_dir)


def save_voc(ds: Dataset, out_dir: str | os.PathLike[str], *, images: str = "link", masks: bool = True,
             progress: ProgressFn | None = None) -> SaveResult:
    """Write `out_dir/{Annotations, JPEGImages, ImageSets/Main/default.txt}` and, when masks exist,
    `SegmentationObject/` and `SegmentationClass/`. `progress` wraps the per-image loops (see `core.progress`)."""
    out = Path(out_dir)
    result = SaveResult(path=out / "Annotations", format="voc", images=len(ds.images),
                        annotations=len(ds.annotations))
    rel = output_names(ds)
    place_images(ds, out_dir=out / "JPEGImages", names=rel, mode=images, result=result, progress=progress)
    names = category_names(ds)
    by_image = ds.annotations_by_image()
    with_masks = masks and any(a.rle is not None for a in ds.annotations)
    overlap_px = overlap_imgs = dropped = 0
    stems = []
    for im in tracked(ds.images, progress=progress, stage="writing labels"):
        objs = by_image.get(im.id, [])
        r = PurePosixPath(rel[im.id])
        stem = str(r.with_suffix(""))
        stems.append(stem)
        img_masks = [mask_of(a) for a in objs] if with_masks else []
        segmented = any(m is not None for m in img_masks)
        xml = annotations_to_voc_xml(im, objs, names=names, filename=r.name, segmented=segmented)
        write_text(out / "Annotations" / f"{stem}.xml", xml)
        result.files += 1
        if segmented:
            index, ov, dr = masks_to_index(img_masks, height=im.height, width=im.width)
            overlap_px += ov
            overlap_imgs += ov > 0
            dropped += dr
            write_bytes(out / "SegmentationObject" / f"{stem}.png", object_index_png(index))
            cls = np.zeros_like(index)
            for k, a in enumerate(objs, start=1):
                if k <= MAX_OBJECTS_IN_PNG:
                    cls[index == k] = min(int(a.category_id), 254)
            write_bytes(out / "SegmentationClass" / f"{stem}.png", object_index_png(cls))
            result.files += 2
    write_text(out / "ImageSets" / "Main" / "default.txt", "".join(s + "\n" for s in stems))
    if with_masks:
        write_text(out / "ImageSets" / "Segmentation" / "default.txt", "".join(s + "\n" for s in stems))
    result.notes += lost_notes(ds, fmt="VOC", scores=True, masks=with_masks, carried=_FLAGS)
    if overlap_px:
        result.notes.append(f"masks overlap in {overlap_imgs} images: {overlap_px} pixels kept only for the later "
                            "object (a SegmentationObject PNG holds one object per pixel)")
    if dropped:
        result.notes.append(f"{dropped} masks of objects beyond the {MAX_OBJECTS_IN_PNG}th in an image dropped")
    return result
