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


# -- numbers in fruits.json, robot.yaml, octree.json, intrinsics: 1e300 is refused before any arithmetic
# (numpy's overflow RuntimeWarnings are printed outside capsys: a subprocess sees all of stderr)

BIG = 1e300


@pytest.fixture(scope="module")
def synth_one(tmp_path_factory):
    from harvestcli.core.synth import SynthConfig, run_synth

    out = tmp_path_factory.mktemp("synth_one")
    run_synth(SynthConfig(frames=1, width=160, height=120, seed=0), out)
    return out


def _harvest(*args):
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-m", "harvestcli", *map(str, args)], capture_output=True, text=True,
                       timeout=300)
    return p.returncode, p.stderr


def _fruit(doc):
    return doc["frames"][0]["fruits"][0]


def _set_centre(doc):
    _fruit(doc)["center_m"] = [BIG, 0.0, 1.0]
    _fruit(doc)["T_camera_fruit"][0][3] = BIG


def _set_t_base_ee(robot):
    robot["T_base_ee"][0][3] = BIG
    for entry in robot.get("frames", {}).values():
        entry["T_base_ee"][0][3] = BIG


PLAN_CASES = {
    "fruit-centre": ("fruits", _set_centre, "frames[0].fruits[0]"),
    "fruit-angles": ("fruits", lambda d: (_fruit(d).pop("T_camera_fruit"), _fruit(d).update(center_m=[0, 0, BIG])),
                     "frames[0].fruits[0]"),
    "fruit-radius": ("fruits", lambda d: _fruit(d).update(radius_m=BIG), "frames[0].fruits[0]: radius_m"),
    "T_base_ee": ("robot", _set_t_base_ee, "T_base_ee"),
    "T_ee_gripper-quat": ("robot", lambda r: r.update(T_ee_gripper={"xyz": [0, 0, BIG], "quat_xyzw": [0, 0, 0, 1]}),
                          "key T_ee_gripper"),
    "T_gripper_camera": ("robot", lambda r: r["T_gripper_camera"][0].__setitem__(0, BIG), "key T_gripper_camera"),
    "observe-distance": ("robot", lambda r: r.update(observe_distance_m=BIG), "key observe_distance_m"),
    "workspace": ("robot", lambda r: r["workspace"].update(max_m=[BIG, BIG, BIG]), "key workspace.max_m"),
    "obstacle": ("octree", lambda o: o["obstacles"][0].update(min_m=[-BIG] * 3, max_m=[BIG] * 3), "obstacles[0]"),
}


@pytest.mark.parametrize("case", sorted(PLAN_CASES))
def test_plan_refuses_absurd_numbers_in_one_line(synth_one, tmp_path, case):
    import json

    import yaml

    fruits = json.loads((synth_one / "fruits_gt.json").read_text())
    robot = yaml.safe_load((synth_one / "robot.yaml").read_text())
    frame = fruits["frames"][0]
    octree = {"frame_id": frame["frame_id"], "frames": [frame["key"]], "voxel_size_m": 0.05, "obstacles": [
        {"id": 0, "class": "leaf", "min_m": [0.5, 0.5, 0.5], "max_m": [0.6, 0.6, 0.6]}]}
    which, change, entry = PLAN_CASES[case]
    change({"fruits": fruits, "robot": robot, "octree": octree}[which])
    files = {"fruits": tmp_path / "fruits.json", "robot": tmp_path / "robot.yaml", "octree": tmp_path / "octree.json"}
    files["fruits"].write_text(json.dumps(fruits))
    files["robot"].write_text(yaml.safe_dump(robot))
    files["octree"].write_text(json.dumps(octree))
    code, err = _harvest("plan", "--fruits", files["fruits"], "--robot", files["robot"], "--obstacles",
                         files["octree"], "--out", tmp_path / "plan.json", "--no-progress")
    assert code == 3, err
    assert err.count("\n") == 1 and err.startswith(f"harvest: error: {files[which]}: ") and entry in err, err
    assert not (tmp_path / "plan.json").exists()


@pytest.mark.parametrize("index", [0, 2, 4, 5])  # fx, cx, fy, cy of camera_matrix.data
def test_model_fruits_refuses_absurd_intrinsics_in_one_line(synth_one, tmp_path, index):
    import yaml

    cam = yaml.safe_load((synth_one / "camera.yaml").read_text())
    cam["camera_matrix"]["data"][index] = BIG
    path = tmp_path / "camera.yaml"
    path.write_text(yaml.safe_dump(cam))
    code, err = _harvest("model-fruits", synth_one / "color", "--depth-dir", synth_one / "depth", "--intrinsics",
                         path, "--predictions", synth_one / "annotations.json", "--out", tmp_path / "f.json",
                         "--no-progress")
    assert code == 3, err
    assert err.count("\n") == 1 and str(path) in err and "1e+06" in err, err


@pytest.mark.parametrize("key", ["center_m", "radius_m"])
def test_evaluate_fruits_refuses_absurd_numbers_in_one_line(synth_one, tmp_path, key):
    import json

    doc = json.loads((synth_one / "fruits_gt.json").read_text())
    _fruit(doc)[key] = [BIG, BIG, BIG] if key == "center_m" else BIG
    path = tmp_path / "fruits.json"
    path.write_text(json.dumps(doc))
    code, err = _harvest("evaluate", path, "--gt", synth_one / "fruits_gt.json", "--task", "fruits", "--out",
                         tmp_path / "eval", "--no-progress")
    assert code == 3, err
    assert err.count("\n") == 1 and f"{path}: frames[0].fruits[0]: '{key}'" in err, err
