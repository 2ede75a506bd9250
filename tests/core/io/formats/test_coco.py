import json

import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.formats.coco import load_coco, mask_from_rle, resolve_image_file, rle_from_mask, save_coco


def _write(tmp_path, data, name="d.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


def _ds(**ann):
    a = {"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 2, 3, 4]}
    a.update(ann)
    return {"images": [{"id": 1, "file_name": "a.png", "width": 10, "height": 8}], "annotations": [a],
            "categories": [{"id": 1, "name": "apple"}, {"id": 2, "name": "branch"}]}


def test_round_trip_masks_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    mask = rng.random((8, 10)) > 0.5
    data = _ds(segmentation=rle_from_mask(mask), score=0.25, center_m=[0, 0, 1])
    p = _write(tmp_path, data)
    ds = load_coco(p)
    save_coco(tmp_path / "out.json", ds)
    back = load_coco(tmp_path / "out.json")
    assert np.array_equal(mask_from_rle(back.annotations[0].rle), mask)
    assert back.annotations[0].score == 0.25 and back.annotations[0].extra["center_m"] == [0, 0, 1]
    assert back.annotations[0].bbox_xywh == (1.0, 2.0, 3.0, 4.0)


@pytest.mark.parametrize(
    "ann, match",
    [
        ({"bbox": [0, 0, -1, 2]}, r"annotations\[0\]: box has negative size"),
        ({"category_id": 7}, r"annotations\[0\]: category_id 7 is not among"),
        ({"score": float("nan")}, r"annotations\[0\]: 'score'"),
        ({"image_id": 9}, r"annotations\[0\]: image_id 9"),
        ({"segmentation": {"size": [4, 4], "counts": "0"}}, r"mask size 4x4 differs"),
        ({"segmentation": {"size": [8, 10], "counts": "!!!!garbage"}}, r"not a valid compressed RLE of a 10x8"),
        ({"segmentation": {"size": [8, 10], "counts": "52"}}, r"not a valid compressed RLE"),  # 5 + 2 != 80
        ({"segmentation": {"size": [8, 10], "counts": "a"}}, r"not a valid compressed RLE"),  # a value cut off
        ({"bbox": [0, 0, 1]}, r"'bbox' must be"),
    ],
)
def test_bad_entries_name_file_and_index(tmp_path, ann, match):
    p = _write(tmp_path, _ds(**ann))
    with pytest.raises(InputError, match=match) as info:
        load_coco(p)
    assert str(p) in str(info.value)


def test_malformed_json(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text('{"images": [')
    with pytest.raises(InputError, match="malformed JSON at line 1"):
        load_coco(p)


def test_missing_key(tmp_path):
    data = _ds()
    del data["annotations"][0]["bbox"]
    with pytest.raises(InputError, match="missing key 'bbox'"):
        load_coco(_write(tmp_path, data))


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda d: d["images"][0].update(id="img1"), r"images\[0\]: 'id' must be an integer, got 'img1'"),
        (lambda d: d["annotations"][0].update(id="a1"), r"annotations\[0\]: 'id' must be an integer, got 'a1'"),
        (lambda d: d["annotations"][0].update(image_id="img1"),
         r"annotations\[0\]: 'image_id' must be an integer, got 'img1'"),
        (lambda d: d["annotations"][0].update(category_id="1"),
         r"annotations\[0\]: 'category_id' must be an integer, got '1'"),
        (lambda d: d["categories"][1].update(id="2"), r"categories\[1\]: 'id' must be an integer, got '2'"),
        (lambda d: d["images"][0].update(id=True), r"images\[0\]: 'id' must be an integer, got True"),
        (lambda d: d["images"][0].update(width=float("nan")), r"images\[0\]: 'width' must be a positive integer"),
    ],
)
def test_ids_must_be_integers(tmp_path, edit, match):
    data = _ds()
    edit(data)
    p = _write(tmp_path, data)
    with pytest.raises(InputError, match=match) as info:
        load_coco(p)
    assert str(info.value).startswith(f"{p}: ")


def test_string_ids_on_image_and_its_annotations(tmp_path):
    data = _ds(image_id="img1")
    data["images"][0]["id"] = "img1"
    with pytest.raises(InputError, match=r"d.json: images\[0\]: 'id' must be an integer"):
        load_coco(_write(tmp_path, data))


def test_integral_float_ids_accepted(tmp_path):
    data = _ds(image_id=1.0, id=3.0)
    ds = load_coco(_write(tmp_path, data))
    assert (ds.annotations[0].id, ds.annotations[0].image_id) == (3, 1)


@pytest.mark.parametrize("where", ["", "images/"])
def test_resolve_image_file_accepts_backslashes(tmp_path, where):
    (tmp_path / where / "sub").mkdir(parents=True)
    (tmp_path / where / "sub/x.jpg").write_bytes(b"")
    assert resolve_image_file(tmp_path, "sub\\x.jpg") == tmp_path / where / "sub/x.jpg"
    assert resolve_image_file(tmp_path, "sub\\y.jpg") == tmp_path / "sub\\y.jpg"  # nowhere: the plain path


def test_an_empty_category_list_means_specs_categories(tmp_path):
    data = _ds()
    data["categories"] = []
    ds = load_coco(_write(tmp_path, data))
    assert [(c["id"], c["name"]) for c in ds.categories][:2] == [(1, "apple"), (2, "branch")]
    data["annotations"][0]["category_id"] = 7
    with pytest.raises(InputError, match="category_id 7 is not among"):
        load_coco(_write(tmp_path, data))
