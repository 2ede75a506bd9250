"""Commands chain without glue (issue #28 item 1): every COCO file harvest writes finds its images by the rule every
reader uses (file_name = the frame key, found under the recorded `info.image_root`, then beside the JSON and in its
images/ folder), `convert` and `train` take `--images DIR`, and a not-found error names the folders searched."""

import json
import shutil
from pathlib import Path

import pytest

SAMPLES = Path(__file__).resolve().parents[2] / "samples" / "orchard"


def _photos(folder: Path, *, n: int = 2, size: int = 160) -> Path:
    """`n` sample tiles shrunk to `size` px in `folder` (t0.jpg, t1.jpg, ...)."""
    import cv2

    folder.mkdir(parents=True)
    for i, f in enumerate(sorted((SAMPLES / "images").glob("*.jpg"))[:n]):
        cv2.imwrite(str(folder / f"t{i}.jpg"), cv2.resize(cv2.imread(str(f)), (size, size)))
    return folder


def _labels(path: Path, names, *, size: int = 160, info=None, extra=None) -> Path:
    """A COCO file at `path` listing `names` (one apple box each), written as plain JSON (no image root unless
    `info` says so)."""
    images = [{"id": i, "file_name": n, "width": size, "height": size, **(extra or {})} for i, n in enumerate(names, 1)]
    anns = [{"id": i, "image_id": i, "category_id": 1, "bbox": [10, 10, 40, 40], "area": 1600, "iscrowd": 0}
            for i in range(1, len(names) + 1)]
    data = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "apple"}]}
    if info is not None:
        data["info"] = info
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def test_label_output_converts_to_cvat_as_it_is(run_cli, tmp_path):
    photos = _photos(tmp_path / "photos")
    code, _, err = run_cli("label", photos, "--out", tmp_path / "L", "--workers", "1", "--no-progress")
    assert code == 0, err
    labels = json.loads((tmp_path / "L/labels.json").read_text())
    assert [im["file_name"] for im in labels["images"]] == ["t0.jpg", "t1.jpg"]  # the frame keys, unchanged
    assert labels["info"]["image_root"] == "../photos"
    code, out, err = run_cli("convert", tmp_path / "L/labels.json", "--to", "cvat", "--out", tmp_path / "C")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "C/images").iterdir()) == ["t0.jpg", "t1.jpg"]


def test_detect_output_converts_and_reads_as_a_source(run_cli, tmp_path):
    photos = _photos(tmp_path / "photos")
    code, _, err = run_cli("detect", photos, "--out", tmp_path / "D", "--imgsz", "160", "--no-progress")
    assert code == 0, err
    pred = json.loads((tmp_path / "D/predictions.json").read_text())
    assert [im["file_name"] for im in pred["images"]] == ["t0.jpg", "t1.jpg"]
    assert pred["info"]["image_root"] == "../photos" and "settings" in pred["info"]
    code, _, err = run_cli("convert", tmp_path / "D/predictions.json", "--to", "cvat", "--out", tmp_path / "C")
    assert code == 0, err
    # a COCO file as a SOURCE honours its image root too
    code, _, err = run_cli("detect", tmp_path / "D/predictions.json", "--out", tmp_path / "D2", "--imgsz", "160",
                           "--no-progress")
    assert code == 0, err
    assert json.loads((tmp_path / "D2/predictions.json").read_text())["info"]["image_root"] == "../photos"


def test_coco_source_honours_a_recorded_image_root(run_cli, tmp_path):
    _photos(tmp_path / "photos")
    labels = _labels(tmp_path / "L/labels.json", ["t0.jpg", "t1.jpg"], info={"image_root": "../photos"})
    code, _, err = run_cli("extract", labels, "--out", tmp_path / "X", "--no-progress")
    assert code == 0, err
    assert len(list((tmp_path / "X/color").iterdir())) == 2


def test_not_found_names_the_folders_searched_and_images_dir_fixes_it(run_cli, tmp_path):
    photos = _photos(tmp_path / "photos")
    labels = _labels(tmp_path / "L/labels.json", ["t0.jpg", "t1.jpg"])  # no image root: bare names
    code, _, err = run_cli("train", labels, "--out", tmp_path / "T", "--epochs", "1", "--imgsz", "64",
                           "--no-progress")
    assert code == 3, err
    assert "images[0]: image file 't0.jpg' not found (2 of 2 image files missing; looked in" in err, err
    assert str(tmp_path / "L") in err
    assert "--images" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("convert", labels, "--to", "cvat", "--out", tmp_path / "C")
    assert code == 3 and "(2 of 2 image files missing; looked in" in err, err
    code, _, err = run_cli("convert", labels, "--to", "cvat", "--out", tmp_path / "C", "--images", photos)
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "C/images").iterdir()) == ["t0.jpg", "t1.jpg"]
    code, _, err = run_cli("train", labels, "--images", photos, "--out", tmp_path / "T", "--epochs", "1",
                           "--imgsz", "64", "--batch", "2", "--no-progress")
    assert code == 0, err


def test_convert_copy_keeps_an_image_root_right(run_cli, tmp_path):
    """--images none writes labels only: the copy's image root must point from its own folder."""
    _photos(tmp_path / "photos")
    labels = _labels(tmp_path / "L/labels.json", ["t0.jpg", "t1.jpg"], info={"image_root": "../photos"})
    code, _, err = run_cli("convert", labels, "--to", "coco", "--out", tmp_path / "a/b/O", "--images", "none")
    assert code == 0, err
    out = json.loads((tmp_path / "a/b/O/labels.json").read_text())
    assert out["info"]["image_root"] == "../../../photos"
    code, _, err = run_cli("convert", tmp_path / "a/b/O/labels.json", "--to", "coco", "--out", tmp_path / "O2")
    assert code == 0, err
    out = json.loads((tmp_path / "O2/labels.json").read_text())
    assert "image_root" not in out.get("info", {})  # the images now lie beside it
    assert (tmp_path / "O2/t0.jpg").is_file()


def test_recording_frames_convert_without_images_and_train_says_extract(run_cli, tmp_path):
    names = ["/camera/color@100", "/camera/color@200"]
    labels = _labels(tmp_path / "L/labels.json", names,
                     extra={"source": "rec.bag", "topic": "/camera/color", "stamp_ns": 100})
    code, out, err = run_cli("convert", labels, "--to", "cvat", "--out", tmp_path / "C")
    assert code == 0, err
    assert "frames of a recording" in out
    assert (tmp_path / "C/annotations.xml").read_text().count("<box") == 2
    code, out, err = run_cli("convert", labels, "--to", "coco", "--out", tmp_path / "B")
    assert code == 0, err
    back = json.loads((tmp_path / "B/labels.json").read_text())
    assert [im["file_name"] for im in back["images"]] == names  # keys kept: nothing to rename
    code, _, err = run_cli("train", labels, "--out", tmp_path / "T", "--epochs", "1", "--imgsz", "64",
                           "--no-progress")
    assert code == 3 and "frames of a recording" in err and "harvest extract rec.bag" in err, err


@pytest.mark.slow
def test_chain_label_convert_train_detect_evaluate(run_cli, tmp_path):
    """The acceptance chain on the 8 sample tiles, each command reading the previous one's output as it is."""
    imgs = tmp_path / "IMGS"
    shutil.copytree(SAMPLES / "images", imgs)
    steps = [
        ("label", imgs, "--out", tmp_path / "L"),
        ("convert", tmp_path / "L/labels.json", "--to", "cvat", "--out", tmp_path / "C"),
        ("convert", tmp_path / "C/annotations.xml", "--to", "coco", "--out", tmp_path / "B"),
        ("convert", tmp_path / "B/labels.json", "--to", "cvat", "--out", tmp_path / "C2"),
        ("train", tmp_path / "B/labels.json", "--epochs", "2", "--imgsz", "320", "--out", tmp_path / "T"),
        ("detect", imgs, "--weights", tmp_path / "T/weights/best.pt", "--out", tmp_path / "D"),
    ]
    for args in steps:
        code, _, err = run_cli(*args, "--no-progress")
        assert code == 0, f"{args[0]}: {err}"
    gt = json.loads((SAMPLES / "annotations.json").read_text())
    for im in gt["images"]:
        im["file_name"] = Path(im["file_name"]).name  # the frame keys of the IMGS folder
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    code, _, err = run_cli("evaluate", tmp_path / "D/predictions.json", "--gt", tmp_path / "gt.json",
                           "--out", tmp_path / "E", "--no-progress")
    assert code == 0, err
    metrics = json.loads((tmp_path / "E/metrics.json").read_text())
    assert metrics["n_gt_images_unpredicted"] == 0
    assert metrics["f1"] > 0.2, metrics["f1"]
