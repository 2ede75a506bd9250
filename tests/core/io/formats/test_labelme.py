import base64
import json

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.formats import load_dataset, save_dataset
from harvestcli.core.io.formats._common import CategoryMap
from harvestcli.core.io.formats.coco import load_coco, mask_from_rle, rle_from_mask
from harvestcli.core.io.formats.labelme import annotations_to_labelme, labelme_to_annotations
from harvestcli.core.io.formats.masks import png_bytes_from_mask
from harvestcli.core.records import Annotation, ImageEntry


def _shape(kind, points, label="apple", **kw):
    return {"label": label, "points": points, "group_id": None, "shape_type": kind, "flags": {}, **kw}


def _doc(shapes, w=20, h=10):
    return {"version": "5.5.0", "flags": {}, "shapes": shapes, "imagePath": "a.png", "imageData": None,
            "imageHeight": h, "imageWidth": w}


CROP = np.array([[0, 1, 1], [1, 1, 0]], dtype=bool)
CROP_B64 = base64.b64encode(png_bytes_from_mask(CROP)).decode()


def test_parse_shapes():
    shapes = [
        _shape("rectangle", [[5.5, 6.0], [1.25, 2.0]], score=0.5),
        _shape("mask", [[2, 3], [4, 4]], label="branch", mask=CROP_B64),
        _shape("polygon", [[1, 1], [5, 1], [5, 4], [1, 4]]),
        _shape("rectangle", [[0, 0], [9, 9]], group_id=7),
        _shape("mask", [[2, 3], [4, 4]], mask=CROP_B64, group_id=7),
        _shape("point", [[1, 1]]),
    ]
    skipped = {}
    info, anns = labelme_to_annotations(_doc(shapes), source="a.json", categories=CategoryMap(), skipped=skipped)
    assert skipped == {"point": 1}
    assert len(anns) == 4
    assert anns[0].bbox_xywh == (1.25, 2.0, 4.25, 4.0) and anns[0].score == 0.5 and anns[0].rle is None
    m = mask_from_rle(anns[1].rle)
    assert anns[1].category_id == 2 and np.array_equal(m[3:5, 2:5], CROP) and m.sum() == CROP.sum()
    assert anns[1].bbox_xywh == (2.0, 3.0, 3.0, 2.0)
    poly = mask_from_rle(anns[2].rle)  # LabelMe fills polygons boundary included
    assert poly[1:5, 1:6].all() and poly.sum() == 20
    assert anns[3].bbox_xywh == (0.0, 0.0, 9.0, 9.0) and anns[3].rle is not None  # grouped rectangle + mask


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"shapes": []}, "missing 'imagePath'"),
        ([1, 2], "not a LabelMe file"),
        (_doc([_shape("mask", [[2, 3], [5, 4]], mask=CROP_B64)]), r"shapes\[0\]: mask is 3x2 but its points span 4x2"),
        (_doc([_shape("mask", [[2, 3], [4, 4]], mask="%%%")]), r"shapes\[0\]: 'mask' is not valid base64"),
        (_doc([_shape("rectangle", [[1, 1]])]), r"shapes\[0\]: a rectangle needs two points"),
        (_doc([_shape("polygon", [[1, "a"]])]), r"shapes\[0\]: 'points' must be"),
        (_doc([{"points": []}]), r"shapes\[0\]: missing 'label'"),
    ],
)
def test_parse_errors(doc, match):
    with pytest.raises(InputError, match=match):
        labelme_to_annotations(doc, source="a.json", categories=CategoryMap())


def test_serialize_mask_shape_is_tight_inclusive_crop():
    m = np.zeros((10, 20), bool)
    m[3:5, 2:5] = CROP
    ann = Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1, 2, 5, 4), rle=rle_from_mask(m))
    doc = annotations_to_labelme(ImageEntry(id=1, file_name="a.png", width=20, height=10), [ann],
                                 names={1: "apple"}, image_path="a.png")
    assert doc["imageData"] is None and doc["imagePath"] == "a.png"
    rect, mask = doc["shapes"]
    assert rect["shape_type"] == "rectangle" and rect["points"] == [[1.0, 2.0], [6.0, 6.0]]
    assert mask["shape_type"] == "mask" and mask["points"] == [[2, 3], [4, 4]]
    assert rect["group_id"] == mask["group_id"] == 1


def test_round_trip(coco_file, tmp_path, same):
    path, _ = coco_file(masks=True, overlap=True)  # LabelMe keeps overlapping masks
    src = load_coco(path)
    r = save_dataset(src, tmp_path / "l", fmt="labelme")
    assert r.notes == []
    doc = json.loads((tmp_path / "l/sub/c.json").read_text())
    assert doc["imagePath"] == "c.png" and (tmp_path / "l/sub/c.png").is_file()
    back = load_dataset(tmp_path / "l", check_images=True)
    same(src, back)
    save_dataset(back, tmp_path / "c", fmt="coco")
    same(src, load_dataset(tmp_path / "c"))


def test_malformed_json_and_missing_image(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(_doc([])))
    with pytest.raises(InputError, match=r"a.json: imagePath 'a.png': image file not found"):
        load_dataset(tmp_path, check_images=True)
    (tmp_path / "a.json").write_text('{"shapes": [, "imagePath": "a.png"}')
    with pytest.raises(InputError, match=r"a.json: malformed JSON at line 1"):
        load_dataset(tmp_path / "a.json", fmt="labelme")
