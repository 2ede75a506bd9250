import json

import numpy as np
import pytest


def _coco(tmp_path, *, n=2):
    import cv2

    from harvestcli.core.io.formats.coco import rle_from_mask, save_coco
    from harvestcli.core.records import Annotation, Dataset, ImageEntry

    src = tmp_path / "src"
    src.mkdir()
    images, anns = [], []
    for i in range(1, n + 1):
        cv2.imwrite(str(src / f"{i:04d}.png"), np.zeros((30, 40, 3), np.uint8))
        images.append(ImageEntry(id=i, file_name=f"{i:04d}.png", width=40, height=30))
        m = np.zeros((30, 40), bool)
        m[5:12, 6:15] = True
        anns.append(Annotation(id=i, image_id=i, category_id=1, bbox_xywh=(6, 5, 9, 7), score=0.5, rle=rle_from_mask(m)))
    save_coco(src / "labels.json", Dataset(images=images, annotations=anns, root=src))
    return src / "labels.json"


@pytest.mark.parametrize("fmt", ["coco", "yolo", "voc", "labelme", "cvat"])
def test_convert_each_format_json_summary(run_cli, tmp_path, fmt):
    gt = _coco(tmp_path)
    code, out, err = run_cli("convert", gt, "--to", fmt, "--out", tmp_path / "out", "--json")
    assert code == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["input_format"] == "coco" and summary["format"] == fmt
    assert summary["images"] == 2 and summary["annotations"] == 2
    assert summary["images_linked"] + summary["images_copied"] == 2
    # the output is self-contained: convert it back
    code, out, err = run_cli("convert", tmp_path / "out", "--to", "coco", "--out", tmp_path / "back", "--json")
    assert code == 0, err
    back = json.loads((tmp_path / "back/labels.json").read_text())
    assert [a["bbox"] for a in back["annotations"]] == [[6.0, 5.0, 9.0, 7.0]] * 2


def test_convert_reports_what_is_lost(run_cli, tmp_path):
    gt = _coco(tmp_path)
    code, out, _ = run_cli("convert", gt, "--to", "yolo", "--out", tmp_path / "y")
    assert code == 0 and "2 scores dropped" in out


@pytest.mark.parametrize(
    "args, code_expected, message",
    [
        (["--to", "tfrecord"], 2, "--to must be one of"),
        (["--to", "yolo", "--images", "symlink"], 2, "--images must be one of"),
    ],
)
def test_usage_errors(run_cli, tmp_path, args, code_expected, message):
    gt = _coco(tmp_path)
    code, _, err = run_cli("convert", gt, *args, "--out", tmp_path / "o")
    assert code == code_expected and message in err


def test_out_is_input_folder_refused(run_cli, tmp_path):
    gt = _coco(tmp_path)
    code, _, err = run_cli("convert", gt, "--to", "coco", "--out", gt.parent)
    assert code == 2 and "input's own folder" in err


def test_bad_inputs_exit_3_one_line(run_cli, tmp_path):
    code, _, err = run_cli("convert", tmp_path / "missing.json", "--to", "yolo", "--out", tmp_path / "o")
    assert code == 3 and "no such file" in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.json"
    bad.write_text('{"images": [')
    code, _, err = run_cli("convert", bad, "--to", "yolo", "--out", tmp_path / "o")
    assert code == 3 and "malformed JSON" in err and "Traceback" not in err


def test_missing_image_exit_3_names_entry(run_cli, tmp_path):
    gt = _coco(tmp_path)
    (gt.parent / "0002.png").unlink()
    code, _, err = run_cli("convert", gt, "--to", "voc", "--out", tmp_path / "o")
    assert code == 3 and "images[1]: image file '0002.png' not found" in err
    code, _, err = run_cli("convert", gt, "--to", "voc", "--out", tmp_path / "o", "--images", "none")
    assert code == 0, err


def test_bad_yolo_line_exit_3(run_cli, tmp_path):
    import cv2

    (tmp_path / "ds/images").mkdir(parents=True)
    (tmp_path / "ds/labels").mkdir()
    cv2.imwrite(str(tmp_path / "ds/images/0003.png"), np.zeros((10, 10, 3), np.uint8))
    (tmp_path / "ds/labels/0003.txt").write_text("0 0.5 0.5 0.1 0.1\n" * 3 + "0 0.5 0.5\n")
    code, _, err = run_cli("convert", tmp_path / "ds", "--to", "coco", "--out", tmp_path / "o")
    assert code == 3 and "labels/0003.txt line 4: expected 5 values (class cx cy w h), got 3" in err


def test_help_has_example(run_cli):
    code, out, _ = run_cli("convert", "--help")
    assert code == 0 and "Example: harvest convert" in out


@pytest.mark.parametrize("fmt, stages", [
    ("coco", ["checking images", "linking images"]),
    ("yolo", ["checking images", "linking images", "writing labels"]),
    ("voc", ["checking images", "linking images", "writing labels"]),
    ("labelme", ["checking images", "linking images", "writing labels"]),
    ("cvat", ["checking images", "linking images", "writing labels"]),
])
def test_progress_on_stderr_and_no_progress(run_cli, tmp_path, fmt, stages):
    gt = _coco(tmp_path, n=3)
    out = tmp_path / "out"
    code, shown, err = run_cli("convert", gt, "--to", fmt, "--out", out, "--json")
    assert code == 0, err
    # run_cli's stderr is not a terminal: plain lines, one per stage at least (the final 'done' line)
    for stage in stages:
        assert f"convert ({stage}): 3 images done in" in err
    code, quiet, err = run_cli("convert", gt, "--to", fmt, "--out", out, "--json", "--no-progress", "--overwrite")
    assert code == 0 and err == ""
    assert quiet == shown  # stdout, --json summary last, is the same either way
    assert json.loads(quiet.strip().splitlines()[-1])["images"] == 3


@pytest.mark.parametrize("fmt", ["yolo", "voc", "labelme", "cvat"])
def test_progress_while_reading_each_format(run_cli, tmp_path, fmt):
    gt = _coco(tmp_path, n=3)
    code, _, err = run_cli("convert", gt, "--to", fmt, "--out", tmp_path / fmt, "--no-progress")
    assert code == 0 and err == ""
    code, _, err = run_cli("convert", tmp_path / fmt, "--to", "coco", "--out", tmp_path / "back", "--json")
    assert code == 0, err
    stage = "checking images" if fmt == "cvat" else "reading labels"
    assert f"convert ({stage}): 3 images done in" in err
