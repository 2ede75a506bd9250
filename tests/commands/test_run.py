"""harvest run: every stage's files and the report from one command, --json, --resume, recordings, bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from tests.commands.test_segment import tiny_segmenter  # noqa: E402
from tests.conftest import SAMPLES  # noqa: E402


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    from harvestcli.core.synth import SynthConfig, run_synth

    out = tmp_path_factory.mktemp("runcmd") / "synth"
    run_synth(SynthConfig(frames=2, seed=12, width=160, height=120, distance_m=(0.4, 0.6)), out)
    return out


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return tiny_segmenter(tmp_path_factory.mktemp("w") / "tiny.pt")


def _folder(d: Path) -> list:
    return [d / "color", "--depth-dir", d / "depth", "--intrinsics", d / "camera.yaml", "--robot", d / "robot.yaml"]


def _run(run_cli, *args):
    code, out, err = run_cli("run", *args, "--device", "cpu", "--no-progress", "--json")
    summary = json.loads(out.strip().splitlines()[-1]) if code == 0 else None
    return code, summary, err


def test_run_writes_every_stage_and_a_self_contained_report(run_cli, synth, weights, tmp_path):
    out = tmp_path / "run"
    code, s, err = _run(run_cli, *_folder(synth), "--weights", weights, "--out", out)
    assert code == 0, err
    assert s["command"] == "run" and s["counts"]["frames"] == 2 and "frames" not in s
    assert Path(s["report"]) == out / "report.html"
    for name in ("predictions.json", "fruits.json", "plan.json", "summary.json", "report.html", "args.yaml",
                 "octree/frames.json", "octree/frames/000000/octree.json", "semantic/000000.png",
                 "overlays/000001.jpg"):
        assert (out / name).is_file(), name
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "http://" not in page and "https://" not in page
    assert all(v.startswith(("data:image/jpeg;base64,", "data:image/png;base64,"))
               for v in re.findall(r'src="([^"]*)"', page))
    assert len(re.findall(r'src="data:', page)) == 4  # per frame: its overlay and its workspace view
    assert set(s["timings"]["stages"]) == {"read", "segment", "fruits", "octree", "plan", "report"}
    plan = json.loads((out / "plan.json").read_text())
    assert s["plan"] == plan["summary"] and plan["frame_id"] == "base"


def test_human_output_names_the_report(run_cli, synth, weights, tmp_path):
    code, out, err = run_cli("run", *_folder(synth), "--weights", weights, "--out", tmp_path / "r", "--limit", "1",
                             "--device", "cpu", "--no-progress")
    assert code == 0, err
    assert "report →" in out and "report.html" in out and "time per stage" in out


def test_resume_skips_frames_already_done(run_cli, synth, weights, tmp_path):
    out = tmp_path / "run"
    code, s, err = _run(run_cli, *_folder(synth), "--weights", weights, "--out", out, "--limit", "1")
    assert code == 0, err and s["counts"]["new"] == 1
    code, s, err = _run(run_cli, *_folder(synth), "--weights", weights, "--out", out, "--resume")
    assert code == 0, err
    assert s["counts"]["resumed"] == 1 and s["counts"]["new"] == 1 and s["counts"]["frames"] == 2


def test_source_without_depth_is_exit_3(run_cli, synth, weights, tmp_path):
    code, out, err = run_cli("run", synth / "color", "--robot", synth / "robot.yaml", "--weights", weights,
                             "--out", tmp_path / "o", "--no-progress")
    assert code == 3
    assert "color" in err and "depth" in err and "Traceback" not in err


def test_missing_weights_and_robot_are_exit_3(run_cli, synth, tmp_path, weights):
    code, _, err = run_cli("run", *_folder(synth), "--weights", tmp_path / "none.pt", "--out", tmp_path / "o")
    assert code == 3 and "none.pt" in err
    args = _folder(synth)[:-1] + [tmp_path / "robot.yaml"]
    code, _, err = run_cli("run", *args, "--weights", weights, "--out", tmp_path / "o")
    assert code == 3 and "robot.yaml" in err


def test_recordings_give_the_folders_plan(run_cli, weights, tmp_path):
    """The synth sample as a folder, a ROS2 bag and a ROS1 bag: the same frame gives the same segmentation, camera
    pose and plan everywhere (model-fruits seeds its subsampling by the mask's content, not the frame key)."""
    plans, preds = {}, {}
    for name, src in (("folder", [SAMPLES / "synth" / "color", "--depth-dir", SAMPLES / "synth" / "depth",
                                  "--intrinsics", SAMPLES / "synth" / "camera.yaml", "--robot", SAMPLES / "robot.yaml"]),
                      ("ros2", [SAMPLES / "synth_ros2" / "recording", "--robot", SAMPLES / "synth_ros2" / "robot.yaml"]),
                      ("ros1", [SAMPLES / "synth_ros1" / "recording.bag", "--robot",
                                SAMPLES / "synth_ros1" / "robot.yaml"])):
        code, s, err = _run(run_cli, *src, "--weights", weights, "--out", tmp_path / name, "--limit", "1")
        assert code == 0, err
        plans[name] = json.loads((tmp_path / name / "plan.json").read_text())
        preds[name] = [{k: a[k] for k in ("bbox", "score", "segmentation")}
                       for a in json.loads((tmp_path / name / "predictions.json").read_text())["annotations"]]

    def picks(p):
        return [{k: v for k, v in x.items() if k not in ("key", "stamp_ns")} for x in p["picks"]]

    assert picks(plans["ros1"]) == picks(plans["ros2"]) == picks(plans["folder"]) and plans["ros2"]["picks"]
    assert preds["folder"] == preds["ros1"] == preds["ros2"]
    assert np.allclose(plans["folder"]["frames"][0]["T_base_camera"], plans["ros2"]["frames"][0]["T_base_camera"])
