import numpy as np
import pytest

from harvestcli.core.errors import InputError
from harvestcli.core.io.formats import load_dataset, save_dataset
from harvestcli.core.io.formats.coco import load_coco, mask_from_rle, rle_from_mask
from harvestcli.core.io.formats.yolo import (
    annotations_to_yolo_lines,
    load_yolo,
    parse_data_yaml,
    yolo_lines_to_annotations,
)
from harvestcli.core.records import Annotation

SIZE = (100, 50)  # width, height
CATS = [1, 2]


@pytest.mark.parametrize(
    "text, boxes, scores",
    [
        ("0 0.5 0.5 0.2 0.4\n", [(40.0, 15.0, 20.0, 20.0)], [None]),
        ("1 0.1 0.2 0.2 0.4 0.75\n\n", [(0.0, 0.0, 20.0, 20.0)], [0.75]),
        ("0 0 0 1 0 1 1 0 1\n", [(0.0, 0.0, 100.0, 50.0)], [None]),  # rectangle polygon: a box, no mask
        ("", [], []),
    ],
)
def test_parse_boxes(text, boxes, scores):
    anns = yolo_lines_to_annotations(text, size_wh=SIZE, category_ids=CATS)
    assert [a.bbox_xywh for a in anns] == boxes
    assert [a.score for a in anns] == scores
    assert all(a.rle is None for a in anns)


def test_parse_polygon_gives_mask_and_its_extent():
    # triangle-ish polygon in normalised coordinates
    anns = yolo_lines_to_annotations("1 0.1 0.2 0.5 0.2 0.5 0.8\n", size_wh=SIZE, category_ids=CATS)
    (a,) = anns
    assert a.category_id == 2
    assert a.bbox_xywh == (10.0, 10.0, 40.0, 30.0)
    m = mask_from_rle(a.rle)
    assert m.shape == (50, 100) and m[15, 45] and not m[35, 15]


@pytest.mark.parametrize(
    "text, match",
    [
        ("0 0.5 0.5", r"^labels/0003.txt line 1: expected 5 values \(class cx cy w h\), got 3$"),
        ("0 0.5 0.5 0.1 0.1\n\n\n2 0.5 0.5 0.1 0.1", r"line 4: class index 2 out of range \(2 classes: 0 apple, 1 branch\)"),
        ("0 0.5 0.5 0.2 1.4", r"line 1: box outside \[0, 1\]"),
        ("0 0.95 0.5 0.2 0.2", r"line 1: box outside \[0, 1\]"),
        ("0 0.5 abc 0.2 0.2", r"line 1: 'abc' is not a number"),
        ("0.5 0.5 0.5 0.2 0.2", r"line 1: class index must be a non-negative integer"),
        ("0 0.1 0.1 1.2 0.1 0.5 0.5", r"line 1: polygon point outside \[0, 1\]"),
        ("0 0.5 0.5 nan 0.2", r"line 1: holds a non-finite value"),
    ],
)
def test_parse_errors_name_file_and_line(text, match):
    with pytest.raises(InputError, match=match):
        yolo_lines_to_annotations(text, size_wh=SIZE, category_ids=CATS, source="labels/0003.txt",
                                  names=["apple", "branch"])


@pytest.mark.parametrize(
    "box, line",
    [
        ((40.0, 15.0, 20.0, 20.0), "0 0.5 0.5 0.2 0.4"),
        ((10.0, 5.0, 33.3333, 10.0), "0 0.2666665 0.2 0.333333 0.2"),
        ((-10.0, 0.0, 30.0, 10.0), "0 0.1 0.1 0.2 0.2"),  # clipped to the image
    ],
)
def test_serialize_boxes(box, line):
    stats = {}
    ann = Annotation(id=1, image_id=1, category_id=1, bbox_xywh=box)
    text = annotations_to_yolo_lines([ann], size_wh=SIZE, class_index={1: 0, 2: 1}, stats=stats)
    assert text == line + "\n"
    assert stats.get("clipped", 0) == (1 if box[0] < 0 else 0)


def test_serialize_then_parse_masks_bit_exact():
    rng = np.random.default_rng(3)
    for _ in range(20):
        m = rng.random((50, 100)) > 0.6  # many pieces and holes
        ann = Annotation(id=1, image_id=1, category_id=2, bbox_xywh=(0, 0, 1, 1), rle=rle_from_mask(m))
        text = annotations_to_yolo_lines([ann], size_wh=SIZE, class_index={1: 0, 2: 1}, segments=True)
        (back,) = yolo_lines_to_annotations(text, size_wh=SIZE, category_ids=CATS)
        assert np.array_equal(mask_from_rle(back.rle), m)
        ys, xs = np.nonzero(m)
        assert back.bbox_xywh == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)


@pytest.mark.parametrize(
    "text, names, match",
    [
        ("names: [apple, branch]\ntrain: images\n", ["apple", "branch"], None),
        ("names: {0: apple, 1: branch}\nnc: 2\n", ["apple", "branch"], None),
        ("names: {0: apple, 2: branch}\n", None, "without gaps"),
        ("names: [apple]\nnc: 2\n", None, "'nc' is 2"),
        ("train: images\n", None, "missing key 'names'"),
        ("names: [apple\n", None, "malformed YAML"),
    ],
)
def test_parse_data_yaml(text, names, match):
    if match:
        with pytest.raises(InputError, match=match):
            parse_data_yaml(text, source="data.yaml")
    else:
        assert parse_data_yaml(text, source="data.yaml")["names"] == names


def test_coco_yolo_coco_boxes_only(coco_file, tmp_path, same):
    path, _ = coco_file(masks=False)
    src = load_coco(path)
    r = save_dataset(src, tmp_path / "y", fmt="yolo")
    assert (tmp_path / "y/labels/sub/c.txt").is_file() and (tmp_path / "y/images/sub/c.png").is_file()
    assert any("scores dropped" in n for n in r.notes)
    back = load_dataset(tmp_path / "y")
    same(src, back, scores=False)
    assert [c["name"] for c in back.categories][:2] == ["apple", "branch"]
    # and back to COCO
    save_dataset(back, tmp_path / "c", fmt="coco")
    same(src, load_dataset(tmp_path / "c/labels.json"), scores=False)


def test_coco_yolo_seg_masks_bit_exact(coco_file, tmp_path, same):
    path, _ = coco_file(masks=True)
    src = load_coco(path)
    r = save_dataset(src, tmp_path / "y", fmt="yolo")
    back = load_yolo(tmp_path / "y/data.yaml")
    # objects 0 have a box that is not their mask's extent: YOLO-seg reads the mask's extent back
    assert any("differ from their mask's extent" in n for n in r.notes)
    same(src, back, boxes=False, scores=False)
    ka = {(a.image_id, i): a for i, a in enumerate(src.annotations)}
    for i, b in enumerate(back.annotations):
        a = ka[(b.image_id, i)]
        if a.rle is None or i % 3 == 1:  # box-only objects and objects whose box is the mask's extent
            assert np.allclose(a.bbox_xywh, b.bbox_xywh, atol=0.01)


def test_label_without_image_and_missing_label(tmp_path):
    import cv2

    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    cv2.imwrite(str(tmp_path / "images/0001.png"), np.zeros((10, 20, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "images/0002.png"), np.zeros((10, 20, 3), np.uint8))
    (tmp_path / "labels/0001.txt").write_text("0 0.5 0.5 0.5 0.5\n")
    notes = []
    ds = load_yolo(tmp_path, notes=notes)
    assert len(ds.images) == 2 and len(ds.annotations) == 1
    assert ds.annotations[0].bbox_xywh == (5.0, 2.5, 10.0, 5.0)
    assert any("no label file" in n for n in notes) and any("class 0 = apple" in n for n in notes)
    (tmp_path / "labels/0003.txt").write_text("0 0.5 0.5 0.5 0.5\n")
    with pytest.raises(InputError, match=r"0003.txt: label file has no image"):
        load_yolo(tmp_path)


def test_bad_line_in_folder_names_the_file(tmp_path):
    import cv2

    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    cv2.imwrite(str(tmp_path / "images/0003.png"), np.zeros((10, 20, 3), np.uint8))
    (tmp_path / "labels/0003.txt").write_text("0 0.5 0.5 0.1 0.1\n" * 3 + "0 0.5 0.5\n")
    with pytest.raises(InputError, match=r"labels/0003.txt line 4: expected 5 values \(class cx cy w h\), got 3"):
        load_dataset(tmp_path)


def test_labelimg_yolo_layout_with_classes_txt(tmp_path):
    import cv2

    cv2.imwrite(str(tmp_path / "x.jpg"), np.zeros((10, 20, 3), np.uint8))
    (tmp_path / "x.txt").write_text("1 0.5 0.5 0.5 0.5\n")
    (tmp_path / "classes.txt").write_text("branch\napple\n")
    ds = load_dataset(tmp_path)
    assert ds.annotations[0].category_id == 1  # class 1 = 'apple' here
