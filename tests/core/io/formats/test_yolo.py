from pathlib import Path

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


def test_exif_turned_jpeg_takes_its_displayed_size(tmp_path):
    """YOLO fractions are of the image as Ultralytics (exif_size) and OpenCV show it: an EXIF orientation 6 JPEG
    stored 40x30 is 30x40."""
    from PIL import Image

    (tmp_path / "images").mkdir()
    (tmp_path / "labels").mkdir()
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.new("RGB", (40, 30)).save(tmp_path / "images/t.jpg", exif=exif)
    (tmp_path / "labels/t.txt").write_text("0 0.5 0.25 0.2 0.1\n")
    ds = load_yolo(tmp_path)
    assert (ds.images[0].width, ds.images[0].height) == (30, 40)
    assert ds.annotations[0].bbox_xywh == pytest.approx((12.0, 8.0, 6.0, 4.0))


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


def _ultralytics_label(image: str) -> str:
    """Ultralytics' img2label_paths, as a string rule: the last /images/ becomes /labels/, the suffix .txt."""
    sa, sb = "/images/", "/labels/"
    return sb.join(image.rsplit(sa, 1)).rsplit(".", 1)[0] + ".txt"


def _coco_in_images_folder(tmp_path):
    """COCO whose file_names sit in images/ (the orchard samples' layout), one of them one folder deeper."""
    import cv2

    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.records import Dataset, ImageEntry

    root = tmp_path / "src"
    names = ["images/a.jpg", "images/b.png", "images/sub/c.png"]
    images, anns = [], []
    for i, name in enumerate(names, start=1):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / name), np.zeros((30, 40, 3), np.uint8))
        images.append(ImageEntry(id=i, file_name=name, width=40, height=30))
        anns.append(Annotation(id=i, image_id=i, category_id=1, bbox_xywh=(2.0 * i, 3.0, 10.5, 7.25)))
    save_coco(root / "annotations.json", Dataset(images=images, annotations=anns, root=root))
    return root / "annotations.json"


def test_writer_uses_ultralytics_layout_and_reads_back(tmp_path):
    src = load_coco(_coco_in_images_folder(tmp_path))
    save_dataset(src, tmp_path / "y", fmt="yolo")
    out = tmp_path / "y"
    written_images = sorted(p.relative_to(out).as_posix() for p in (out / "images").rglob("*") if p.is_file())
    written_labels = sorted(p.relative_to(out).as_posix() for p in (out / "labels").rglob("*.txt"))
    assert written_images == ["images/a.jpg", "images/b.png", "images/sub/c.png"]  # no images/images/
    assert written_labels == ["labels/a.txt", "labels/b.txt", "labels/sub/c.txt"]
    # Ultralytics maps every written image to its written label file
    assert sorted(_ultralytics_label(str(out / p)) for p in written_images) == [str(out / p) for p in written_labels]
    assert (out / "data.yaml").is_file()
    # round trip to COCO: the same boxes per image
    back = load_dataset(out)
    save_dataset(back, tmp_path / "c", fmt="coco")
    again = load_dataset(tmp_path / "c/labels.json", check_images=True)
    def boxes(ds, strip=""):
        names = {im.id: im.file_name.removeprefix(strip) for im in ds.images}
        return sorted((names[a.image_id], a.category_id, a.bbox_xywh) for a in ds.annotations)

    got, want = boxes(again), boxes(src, strip="images/")
    assert [g[:2] for g in got] == [w[:2] for w in want]
    assert np.allclose([g[2] for g in got], [w[2] for w in want], atol=1e-4)  # 8 decimals of the image size


def test_writer_keeps_ultralytics_rule_with_inner_images_folder(tmp_path):
    import cv2

    from harvestcli.core.records import Dataset, ImageEntry

    root = tmp_path / "src"
    (root / "x/images").mkdir(parents=True)
    cv2.imwrite(str(root / "x/images/d.png"), np.zeros((10, 20, 3), np.uint8))
    ds = Dataset(images=[ImageEntry(id=1, file_name="x/images/d.png", width=20, height=10)],
                 annotations=[Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1.0, 2.0, 3.0, 4.0))], root=root)
    save_dataset(ds, tmp_path / "y", fmt="yolo")
    image = tmp_path / "y/images/x/images/d.png"
    assert image.is_file() and Path(_ultralytics_label(str(image))).is_file()
    assert load_dataset(tmp_path / "y").annotations[0].bbox_xywh == (1.0, 2.0, 3.0, 4.0)


@pytest.mark.parametrize("with_yaml", [True, False])
def test_reader_accepts_mirror_layout_of_older_writer(tmp_path, with_yaml):
    import cv2

    # what earlier versions wrote for file_name images/e.png: images/images/e.png + labels/images/e.txt
    (tmp_path / "images/images").mkdir(parents=True)
    (tmp_path / "labels/images").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "images/images/e.png"), np.zeros((10, 20, 3), np.uint8))
    (tmp_path / "labels/images/e.txt").write_text("1 0.5 0.5 0.5 0.5\n")
    if with_yaml:
        (tmp_path / "data.yaml").write_text("path: .\ntrain: images\nval: images\nnames: {0: apple, 1: branch}\n")
    ds = load_yolo(tmp_path)
    assert [im.file_name for im in ds.images] == ["images/e.png"]
    assert [(a.category_id, a.bbox_xywh) for a in ds.annotations] == [(2, (5.0, 2.5, 10.0, 5.0))]


@pytest.mark.parametrize("segments", [False, True])
def test_zero_size_boxes_written_and_read_without_crash(tmp_path, segments):
    anns = [Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(10.0, 5.0, 0.0, 20.0)),
            Annotation(id=2, image_id=1, category_id=1, bbox_xywh=(10.0, 5.0, 30.0, 0.0))]
    text = annotations_to_yolo_lines(anns, size_wh=SIZE, class_index={1: 0, 2: 1}, segments=segments)
    back = yolo_lines_to_annotations(text, size_wh=SIZE, category_ids=CATS)
    assert [a.bbox_xywh for a in back] == [(10.0, 5.0, 0.0, 20.0), (10.0, 5.0, 30.0, 0.0)]
    assert all(a.rle is None for a in back)


def test_box_beyond_declared_width_stays_in_unit_range():
    stats = {}
    ann = Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(150.0, 10.0, 20.0, 10.0))  # image is 100 wide
    text = annotations_to_yolo_lines([ann], size_wh=SIZE, class_index={1: 0}, stats=stats)
    values = [float(v) for v in text.split()[1:]]
    assert values[0] + values[2] / 2 <= 1.0 and stats["clipped"] == 1
