import json

import numpy as np
import pytest

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.io.formats import FORMATS, detect_format, load_dataset, save_dataset
from harvestcli.core.io.formats._common import output_names, safe_relpath
from harvestcli.core.io.formats.coco import load_coco
from harvestcli.core.io.formats.masks import mask_from_polygons, polygon_from_mask
from harvestcli.core.records import Dataset, ImageEntry


@pytest.mark.parametrize("fmt", FORMATS)
def test_detect_written_layouts(coco_file, tmp_path, fmt):
    path, _ = coco_file(masks=True)
    save_dataset(load_coco(path), tmp_path / fmt, fmt=fmt)
    assert detect_format(tmp_path / fmt) == fmt


@pytest.mark.parametrize("fmt", FORMATS)
def test_coco_to_x_to_coco(coco_file, tmp_path, fmt, same):
    """Boxes to 0.01 px and masks bit-exact wherever the format carries them (see each module's docstring)."""
    path, _ = coco_file(masks=True, overlap=False)
    src = load_coco(path)
    save_dataset(src, tmp_path / fmt, fmt=fmt)
    mid = load_dataset(tmp_path / fmt, check_images=True)
    save_dataset(mid, tmp_path / "back", fmt="coco")
    back = load_dataset(tmp_path / "back/labels.json", check_images=True)
    if fmt == "yolo":
        same(src, back, boxes=False, scores=False)
    else:
        same(src, back)


@pytest.mark.parametrize("fmt", FORMATS)
def test_boxes_only_round_trip_exact_everywhere(coco_file, tmp_path, fmt, same):
    path, _ = coco_file(masks=False)
    src = load_coco(path)
    save_dataset(src, tmp_path / fmt, fmt=fmt, images="copy")
    same(src, load_dataset(tmp_path / fmt), scores=fmt != "yolo")


def test_no_masks_option(coco_file, tmp_path):
    path, _ = coco_file(masks=True)
    r = save_dataset(load_coco(path), tmp_path / "y", fmt="yolo", masks=False)
    assert any("masks dropped" in n for n in r.notes)
    assert all(len(line.split()) == 5 for line in (tmp_path / "y/labels/a.txt").read_text().splitlines())


def test_images_are_hard_linked(coco_file, tmp_path):
    path, _ = coco_file(masks=False)
    r = save_dataset(load_coco(path), tmp_path / "v", fmt="voc", images="link")
    assert r.images_linked == 3
    assert (tmp_path / "v/JPEGImages/a.png").stat().st_ino == (path.parent / "a.png").stat().st_ino


def test_missing_image_in_coco_names_entry(coco_file):
    path, _ = coco_file(masks=False)
    (path.parent / "b.png").unlink()
    with pytest.raises(InputError, match=r"gt.json: images\[1\]: image file 'b.png' not found"):
        load_dataset(path, check_images=True)


def test_declared_size_not_the_files_names_entry(coco_file):
    path, _ = coco_file(masks=False)
    data = json.loads(path.read_text())
    data["images"][1]["width"] = 20  # b.png is 40x30
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=r"gt.json: images\[1\] 'b.png': declared 20x30 but the file is 40x30$"):
        load_dataset(path, check_images=True)
    assert load_dataset(path).images[1].width == 20  # labels only (--images none): nothing to compare with


def test_declared_size_may_be_the_exif_turned_one(tmp_path):
    from PIL import Image

    exif = Image.Exif()
    exif[0x0112] = 6  # stored 40x30, shown turned by 90 degrees: 30x40
    Image.new("RGB", (40, 30)).save(tmp_path / "t.jpg", exif=exif)
    for w, h in [(40, 30), (30, 40)]:
        data = {"images": [{"id": 1, "file_name": "t.jpg", "width": w, "height": h}], "annotations": []}
        (tmp_path / "t.json").write_text(json.dumps(data))
        assert load_dataset(tmp_path / "t.json", check_images=True).images[0].width == w


def test_coco_windows_separators_found_and_converted(coco_file, tmp_path, same):
    path, _ = coco_file(masks=False)
    data = json.loads(path.read_text())
    data["images"][2]["file_name"] = "sub\\c.png"
    path.write_text(json.dumps(data))
    src = load_dataset(path, check_images=True)
    save_dataset(src, tmp_path / "y", fmt="yolo")
    assert (tmp_path / "y/images/sub/c.png").is_file() and (tmp_path / "y/labels/sub/c.txt").is_file()
    save_dataset(src, tmp_path / "c", fmt="coco")
    back = load_dataset(tmp_path / "c/labels.json", check_images=True)
    assert back.images[2].file_name == "sub/c.png"
    assert [a.bbox_xywh for a in back.annotations] == [a.bbox_xywh for a in src.annotations]


@pytest.mark.parametrize(
    "setup, match",
    [
        (lambda p: (p / "x.json").write_text("[]"), "COCO results list"),
        (lambda p: (p / "x.json").write_text('{"a": 1}'), "neither a COCO dataset"),
        (lambda p: (p / "x.xml").write_text("<foo/>"), "neither CVAT"),
        (lambda p: (p / "x.txt").write_text(""), "unknown label file type .txt"),
    ],
)
def test_detect_errors(tmp_path, setup, match):
    setup(tmp_path)
    target = next(tmp_path.iterdir())
    with pytest.raises(InputError, match=match):
        detect_format(target)


def test_detect_empty_folder_and_missing(tmp_path):
    with pytest.raises(InputError, match="cannot tell the label format"):
        detect_format(tmp_path)
    with pytest.raises(InputError, match="no such file"):
        load_dataset(tmp_path / "nope")
    with pytest.raises(UsageError):
        save_dataset(Dataset(images=[], annotations=[]), tmp_path / "o", fmt="tfrecord")


@pytest.mark.parametrize(
    "name, rel",
    [
        ("a.png", "a.png"),
        ("sub/b.jpg", "sub/b.jpg"),
        ("/camera/color/image_raw@1700000000123456789", "camera_color_image_raw_1700000000123456789"),
        ("../up/c.png", "up/c.png"),
        ("/abs/d.png", "d.png"),
        ("苹果.jpg", "image.jpg"),  # only odd characters: a visible name with its suffix, not '.jpg'
        ("/photos/梨.jpg", "image.jpg"),
    ],
)
def test_safe_relpath(name, rel):
    assert safe_relpath(name) == rel


def test_output_names_unique_by_stem():
    ds = Dataset(images=[ImageEntry(id=1, file_name="a.png", width=1, height=1),
                         ImageEntry(id=2, file_name="a.jpg", width=1, height=1)], annotations=[])
    assert output_names(ds) == {1: "a.png", 2: "a_2.jpg"}
    ds = Dataset(images=[ImageEntry(id=1, file_name="苹果.jpg", width=1, height=1),
                         ImageEntry(id=2, file_name="梨.jpg", width=1, height=1)], annotations=[])
    assert output_names(ds) == {1: "image.jpg", 2: "image_2.jpg"}


def test_polygon_trace_is_exact_on_random_masks():
    rng = np.random.default_rng(1)
    for _ in range(50):
        h, w = (int(v) for v in rng.integers(1, 25, 2))
        m = rng.random((h, w)) > rng.random()
        p = polygon_from_mask(m)
        assert np.array_equal(mask_from_polygons([p], height=h, width=w), m)


def test_recording_keys_convert_with_images_none(tmp_path):
    from harvestcli.core.io.formats.coco import save_coco
    from harvestcli.core.records import Annotation

    key = "/camera/color/image_raw@1700000000123456789"
    ds = Dataset(images=[ImageEntry(id=1, file_name=key, width=64, height=48, extra={"stamp_ns": 1700000000123456789})],
                 annotations=[Annotation(id=1, image_id=1, category_id=1, bbox_xywh=(1, 2, 3, 4), score=0.5)],
                 root=tmp_path)
    save_coco(tmp_path / "p.json", ds)
    with pytest.raises(InputError, match="image file"):
        load_dataset(tmp_path / "p.json", check_images=True)
    r = save_dataset(load_dataset(tmp_path / "p.json"), tmp_path / "v", fmt="voc", images="none")
    assert any("stamp_ns" in n for n in r.notes)
    assert (tmp_path / "v/Annotations/camera_color_image_raw_1700000000123456789.xml").is_file()
    r = save_dataset(load_dataset(tmp_path / "p.json"), tmp_path / "c", fmt="coco", images="none")
    assert json.loads((tmp_path / "c/labels.json").read_text())["images"][0]["file_name"] == key


@pytest.mark.parametrize("fmt", FORMATS)
def test_progress_hook_wraps_each_per_image_loop(coco_file, tmp_path, fmt):
    """Core prints nothing: it hands each per-image loop to the caller's `progress(items, total, stage)`, which
    must see every item once and give them back in order (the output equals one written without the hook)."""
    path, _ = coco_file(masks=True)
    src = load_coco(path)
    calls = []

    def progress(items, total, stage):
        seen = list(items)
        calls.append((stage, total, len(seen)))
        return iter(seen)

    n = len(src.images)
    save_dataset(src, tmp_path / "plain", fmt=fmt)
    result = save_dataset(src, tmp_path / fmt, fmt=fmt, progress=progress)
    assert ("linking images", n, n) in calls
    if fmt != "coco":
        assert ("writing labels", n, n) in calls
    assert result.images == n
    plain = sorted(p.relative_to(tmp_path / "plain").as_posix() for p in (tmp_path / "plain").rglob("*"))
    tracked = sorted(p.relative_to(tmp_path / fmt).as_posix() for p in (tmp_path / fmt).rglob("*"))
    assert tracked == plain
    calls.clear()
    back = load_dataset(tmp_path / fmt, check_images=True, progress=progress)
    assert len(back.images) == n
    assert [c[0] for c in calls] == ["checking images" if fmt in ("coco", "cvat") else "reading labels"]
    assert calls[0][1] == calls[0][2] == n
