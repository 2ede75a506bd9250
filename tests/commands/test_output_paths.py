"""Every command checks its output paths before any work: a wrong-kind output is bad input (exit 3, one line
naming the path), not an internal error after the computation."""

import pytest

from tests.conftest import SAMPLES

SYNTH = SAMPLES / "synth"
ROS1 = SAMPLES / "synth_ros1"
IMAGES = SAMPLES / "orchard" / "images"
RGBD = ("--depth-dir", SYNTH / "depth", "--intrinsics", SYNTH / "camera.yaml")

# (id, argv with {F} an existing file, {D} an existing empty folder, {O} a fresh path; the path the message names)
CASES = [
    ("detect", ["detect", IMAGES, "--out", "{F}"], "{F}"),
    ("detect-mcap", ["detect", IMAGES, "--out", "{O}", "--mcap-out", "{D}"], "{D}"),
    ("detect-under-file", ["detect", IMAGES, "--out", "{F}/run"], "{F}/run"),
    ("segment", ["segment", IMAGES, "--out", "{F}"], "{F}"),
    ("segment-mcap", ["segment", IMAGES, "--out", "{O}", "--mcap-out", "{F}/log.mcap"], "{F}/log.mcap"),
    ("label", ["label", IMAGES, "--out", "{F}"], "{F}"),
    ("extract", ["extract", IMAGES, "--out", "{F}"], "{F}"),
    ("evaluate", ["evaluate", SYNTH / "annotations.json", "--gt", SYNTH / "annotations.json", "--out", "{F}"], "{F}"),
    ("model-fruits", ["model-fruits", ROS1 / "recording.bag", "--predictions", ROS1 / "annotations.json",
                      "--out", "{D}"], "{D}"),
    ("model-fruits-ply", ["model-fruits", SYNTH / "color", *RGBD, "--predictions", SYNTH / "annotations.json",
                          "--out", "{O}/fruits.json", "--ply", "{F}"], "{F}"),
    ("model-fruits-mcap", ["model-fruits", SYNTH / "color", *RGBD, "--predictions", SYNTH / "annotations.json",
                           "--out", "{O}/fruits.json", "--mcap-out", "{D}"], "{D}"),
    ("build-octree", ["build-octree", SYNTH / "annotations.json", "--predictions", SYNTH / "annotations.json", *RGBD,
                      "--limit", "1", "--out", "{F}"], "{F}"),
    ("build-octree-mcap", ["build-octree", SYNTH / "annotations.json", "--predictions", SYNTH / "annotations.json",
                           *RGBD, "--limit", "1", "--out", "{O}", "--mcap-out", "{D}"], "{D}"),
    ("plan", ["plan", "--fruits", SYNTH / "fruits_gt.json", "--robot", SYNTH / "robot.yaml", "--out", "{D}"], "{D}"),
    ("plan-under-file", ["plan", "--fruits", SYNTH / "fruits_gt.json", "--robot", SYNTH / "robot.yaml",
                         "--out", "{F}/plan.json"], "{F}/plan.json"),
    ("plan-mcap", ["plan", "--fruits", SYNTH / "fruits_gt.json", "--robot", SYNTH / "robot.yaml",
                   "--out", "{O}/plan.json", "--mcap-out", "{D}"], "{D}"),
    ("convert", ["convert", SAMPLES / "orchard" / "annotations.json", "--to", "yolo", "--out", "{F}"], "{F}"),
    ("export", ["export", "--out", "{D}"], "{D}"),
    ("train", ["train", SAMPLES / "orchard" / "annotations.json", "--out", "{F}", "--epochs", "1"], "{F}"),
    ("run", ["run", SYNTH / "color", *RGBD, "--robot", SYNTH / "robot.yaml", "--out", "{F}"], "{F}"),
    ("demo", ["demo", "--out", "{F}"], "{F}"),
    ("synth", ["synth", "--out", "{F}/x", "--frames", "1"], "{F}/x"),
]


@pytest.mark.parametrize("argv, named", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_wrong_kind_output_is_bad_input_before_any_work(run_cli, tmp_path, argv, named):
    f, d, o = tmp_path / "F", tmp_path / "D", tmp_path / "O"
    f.write_text("keep")
    d.mkdir()

    def fill(a):
        return str(a).format(F=f, D=d, O=o)

    code, out, err = run_cli(*(fill(a) for a in argv), "--json")
    lines = err.strip().splitlines()
    assert code == 3, err
    problem = {"{F}": "exists and is not a folder", "{D}": "is a folder, expected a file path"}.get(
        named, f"parent {f} is not a folder")
    assert lines == [f"harvest: error: {fill(named)}: {problem}"], err
    assert "internal error" not in err and "Traceback" not in err
    assert out == ""
    # nothing was written: the file is untouched, the folder still empty, the fresh output not created
    assert f.read_text() == "keep" and not list(d.iterdir()) and not o.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["D", "F"]


def test_late_os_error_naming_a_path_is_bad_input(run_cli, monkeypatch):
    import harvestcli.cli as cli

    def refuse(**_):
        raise PermissionError(13, "Permission denied", "/ro/plan.json")

    monkeypatch.setattr(cli, "app", refuse)
    code, out, err = run_cli("plan")
    assert code == 3 and err == "harvest: error: /ro/plan.json: Permission denied\n"

    def rename(**_):
        raise IsADirectoryError(21, "Is a directory", "/w/.plan.tmp", None, "/w/D")

    monkeypatch.setattr(cli, "app", rename)
    code, out, err = run_cli("plan")
    assert code == 3 and err == "harvest: error: /w/.plan.tmp → /w/D: Is a directory\n"


@pytest.mark.parametrize("error", [OSError("no filename here"), ValueError("a bug")], ids=["oserror", "valueerror"])
def test_other_errors_stay_internal(run_cli, monkeypatch, error):
    import harvestcli.cli as cli

    def fail(**_):
        raise error

    monkeypatch.setattr(cli, "app", fail)
    code, out, err = run_cli("plan")
    assert code == 1 and "internal error" in err and len(err.strip().splitlines()) == 1
