"""Numeric options and numbers read from input files: NaN, infinities and absurd sizes are refused up front
(usage: exit 2 with typer's "Invalid value for '--x'"; files: exit 3 naming the file and the entry)."""

from __future__ import annotations

import pytest
import typer

from harvestcli.cli import app


def _numeric_options(kind: type) -> list[tuple[str, str]]:
    """(command, --option) for every option of every command whose value is a `kind` (float or int)."""
    found = []
    root = typer.main.get_command(app)
    for name, command in sorted(root.commands.items()):
        for param in command.params:
            if param.param_type_name != "option" or getattr(param, "is_flag", False):
                continue
            descriptor = getattr(param, "type_descriptor", None)  # Typer >= 0.29 (pydantic coercion)
            if descriptor is not None:
                is_kind = descriptor.annotation is kind
            else:  # older Typer: a click ParamType
                is_kind = getattr(param.type, "name", "") == kind.__name__
            if is_kind:
                found.append((name, max(param.opts, key=len)))
    return found


FLOAT_OPTIONS = _numeric_options(float)


def test_the_walk_finds_the_float_options():
    assert ("extract", "--start") in FLOAT_OPTIONS and ("train", "--lr") in FLOAT_OPTIONS
    assert ("model-fruits", "--depth-scale") in FLOAT_OPTIONS and len(FLOAT_OPTIONS) > 40


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "1e400"])
@pytest.mark.parametrize(("command", "option"), FLOAT_OPTIONS)
def test_every_float_option_refuses_non_finite_values(run_cli, command, option, value):
    code, out, err = run_cli(command, f"{option}={value}")
    assert code == 2, (command, option, value, out, err)
    assert f"Invalid value for '{option}'" in err


@pytest.mark.parametrize(("command", "option", "value"), [
    ("detect", "--imgsz", "320000"), ("detect", "--imgsz", "100"), ("segment", "--imgsz", "8192"),
    ("run", "--imgsz", "320000"), ("export", "--imgsz", "320000"), ("train", "--imgsz", "320000"),
    ("train", "--val-imgsz", "100"), ("detect", "--tile", "1000000"), ("detect", "--tile", "8"),
    ("detect", "--batch", "1000000"), ("segment", "--batch", "1000000"), ("train", "--batch", "1000000"),
    ("train", "--epochs", "1000000000"), ("synth", "--frames", "1000000000"), ("synth", "--seed", str(2**32)),
    ("synth", "--workers", "100000"), ("label", "--workers", "100000"), ("train", "--workers", "100000"),
    ("train", "--threads", "100000"), ("export", "--opset", "1000"),
    ("model-fruits", "--depth-scale", "0"), ("extract", "--start", "-1"), ("build-octree", "--voxel", "0"),
    ("train", "--lr", "0"), ("train", "--width", "0"), ("detect", "--iou", "0"),
])
def test_sizes_and_scales_have_sane_bounds(run_cli, command, option, value):
    code, out, err = run_cli(command, f"{option}={value}")
    assert code == 2, (out, err)
    assert f"Invalid value for '{option}'" in err


def test_a_sane_value_still_passes(run_cli, tmp_path):
    code, _, err = run_cli("synth", "--out", tmp_path / "s", "--frames", "1", "--seed", str(2**32 - 1),
                           "--no-progress")
    assert code == 0, err


# -- COCO boxes: finite, w, h >= 0, on their image (the one reader behind convert, train, evaluate, label --fit)

def _coco(tmp_path, name, box):
    import json

    import numpy as np
    from PIL import Image

    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(tmp_path / "a.png")
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps({
        "images": [{"id": 1, "file_name": "a.png", "width": 64, "height": 48}],
        "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": box, "score": 0.9}],
        "categories": [{"id": 1, "name": "apple"}, {"id": 2, "name": "branch"}]}))
    return path


BAD_BOXES = {"far": [1e20, 1e20, 5, 5], "huge": [0, 0, 1e308, 1e308], "left": [-30, 0, 20, 10],
             "tall": [0, -100, 5, 200]}


@pytest.mark.parametrize("name", sorted(BAD_BOXES))
@pytest.mark.parametrize("command", ["convert", "train", "evaluate-gt", "evaluate-pred"])
def test_a_coco_box_off_its_image_is_refused_naming_the_annotation(run_cli, tmp_path, command, name):
    bad = _coco(tmp_path, name, BAD_BOXES[name])
    if command == "convert":
        args = ["convert", bad, "--to", "yolo", "--out", tmp_path / "out"]
    elif command == "train":
        args = ["train", bad, "--out", tmp_path / "run", "--epochs", "1", "--no-progress"]
    else:
        good = _coco(tmp_path, "good", [10, 10, 20, 20])
        gt, pred = (bad, good) if command == "evaluate-gt" else (good, bad)
        args = ["evaluate", pred, "--gt", gt, "--out", tmp_path / "eval", "--no-progress"]
    code, out, err = run_cli(*args)
    assert code == 3, (out, err)
    assert err.count("\n") == 1 and f"{name}.json: annotations[0]: box" in err, err
    assert not (tmp_path / "out").exists() and not (tmp_path / "run" / "weights").exists()


def test_a_box_cut_by_the_image_edge_still_converts(run_cli, tmp_path):
    path = _coco(tmp_path, "edge", [60, 40, 10, 10])
    code, _, err = run_cli("convert", path, "--to", "yolo", "--out", tmp_path / "out", "--no-progress")
    assert code == 0, err
    assert (tmp_path / "out" / "labels" / "a.txt").read_text().split()[1:] == ["0.96875", "0.91666667", "0.0625",
                                                                              "0.16666667"]
