"""`harvest model-fruits` on a tiny synthetic RGB-D set."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    from harvestcli.core.synth import SynthConfig, run_synth

    out = tmp_path_factory.mktemp("fruits") / "synth"
    run_synth(SynthConfig(frames=2, seed=5, width=320, height=240, distance_m=(0.35, 0.5)), out)
    return out


def _folder_args(d):
    return [d / "color", "--depth-dir", d / "depth", "--intrinsics", d / "camera.yaml",
            "--predictions", d / "annotations.json"]


def test_folder_source_writes_fruits_json_matching_the_ground_truth(run_cli, synth_dir, tmp_path):
    out = tmp_path / "fruits.json"
    code, stdout, stderr = run_cli("model-fruits", *_folder_args(synth_dir), "--out", out, "--json", "--no-progress",
                                   "--ply", tmp_path / "ply", "--mcap-out", tmp_path / "fruits.mcap")
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    gt = json.loads((synth_dir / "fruits_gt.json").read_text())
    n_gt = sum(len(f["fruits"]) for f in gt["frames"])
    assert summary["frames"] == 2 and summary["fruits"] == n_gt and summary["unmatched_frames"] == 0
    data = json.loads(out.read_text())
    assert [f["key"] for f in data["frames"]] == [f["key"] for f in gt["frames"]]  # color/NNNNNN.png
    for fr in data["frames"]:
        assert set(fr) >= {"key", "stamp_ns", "frame_id", "intrinsics", "fruits"}
        assert fr["frame_key"] == fr["key"].split("/")[-1]
        assert set(fr["intrinsics"]) == {"fx", "fy", "cx", "cy", "width", "height"}
        for f in fr["fruits"]:
            assert set(f) >= {"id", "annotation_id", "status", "reason", "center_m", "radius_m", "theta_rad",
                              "phi_rad", "T_camera_fruit", "n_points", "votes"}
            assert f["status"] in ("ok", "rejected")
    # the fruits are where the ground truth has them
    truth = {g["annotation_id"]: g for fr in gt["frames"] for g in fr["fruits"]}
    errs = [np.linalg.norm(np.subtract(f["center_m"], truth[f["annotation_id"]]["center_m"]))
            for fr in data["frames"] for f in fr["fruits"] if f["status"] == "ok"]
    assert len(errs) >= 0.8 * n_gt and np.median(errs) < 0.005
    assert data["config"]["silhouette"] is True and data["config"]["orient_map"] == "ray"
    assert summary["fit_cpu_ms_per_fruit"] > 0
    # viewing outputs
    plys = sorted((tmp_path / "ply").glob("*.ply"))
    assert [p.name for p in plys] == ["color_000000.ply", "color_000001.ply"]
    head = plys[0].read_bytes()[:400]
    assert head.startswith(b"ply\nformat binary_little_endian 1.0\n") and b"property uchar red" in head
    from mcap.reader import make_reader

    with open(tmp_path / "fruits.mcap", "rb") as fh:
        msgs = list(make_reader(fh).iter_messages())
    assert len(msgs) == 2
    schema, channel, message = msgs[0]
    assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "jsonschema"
    assert channel.message_encoding == "json"
    scene = json.loads(message.data)
    n_ok = sum(f["status"] == "ok" for f in data["frames"][0]["fruits"])
    assert len(scene["entities"]) == n_ok
    assert scene["entities"][0]["spheres"] and scene["entities"][0]["arrows"]


def test_coco_source_and_resume(run_cli, synth_dir, tmp_path):
    out = tmp_path / "fruits.json"
    args = [synth_dir / "annotations.json", "--depth-dir", synth_dir / "depth", "--intrinsics",
            synth_dir / "camera.yaml", "--predictions", synth_dir / "annotations.json", "--out", out, "--json",
            "--no-progress", "--method", "lsq"]
    code, stdout, stderr = run_cli("model-fruits", *args)
    assert code == 0, stderr
    first = out.read_text()
    assert "frame_key" not in first  # the COCO source's keys are the file_names
    code, stdout, stderr = run_cli("model-fruits", *args, "--resume")
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    assert summary["resumed"] == 2 and summary["fruits"] == 0
    assert json.loads(out.read_text())["frames"] == json.loads(first)["frames"]
    # a resume with another method, source or predictions file would keep results that do not match them
    other = tmp_path / "other.json"
    other.write_text((synth_dir / "annotations.json").read_text())
    for _i, swap in enumerate([("--method", "ransac"), ("--predictions", other)]):
        changed = list(args)
        changed[changed.index(swap[0]) + 1] = swap[1]
        code, _, stderr = run_cli("model-fruits", *changed, "--resume")
        assert code == 2 and "--resume" in stderr and str(out) in stderr, stderr
    assert json.loads(out.read_text())["frames"] == json.loads(first)["frames"]


def test_frame_without_depth_is_an_input_error(run_cli, synth_dir, tmp_path):
    empty = tmp_path / "no-depth"
    empty.mkdir()
    code, _, stderr = run_cli("model-fruits", synth_dir / "color", "--depth-dir", empty, "--intrinsics",
                              synth_dir / "camera.yaml", "--predictions", synth_dir / "annotations.json",
                              "--out", tmp_path / "f.json", "--no-progress")
    assert code == 3
    assert "000000.png" in stderr and "depth" in stderr
    code, _, stderr = run_cli("model-fruits", synth_dir / "color", "--intrinsics", synth_dir / "camera.yaml",
                              "--predictions", synth_dir / "annotations.json", "--out", tmp_path / "f.json",
                              "--no-progress")
    assert code == 3 and "--depth-dir" in stderr
    assert not (tmp_path / "f.json").exists()


def test_predictions_for_other_frames_are_an_input_error(run_cli, synth_dir, tmp_path):
    preds = json.loads((synth_dir / "annotations.json").read_text())
    for im in preds["images"]:
        im["file_name"] = "elsewhere/" + im["file_name"].replace("color/", "x")
    other = tmp_path / "preds.json"
    other.write_text(json.dumps(preds))
    code, _, stderr = run_cli("model-fruits", synth_dir / "color", "--depth-dir", synth_dir / "depth",
                              "--intrinsics", synth_dir / "camera.yaml", "--predictions", other,
                              "--out", tmp_path / "f.json", "--no-progress")
    assert code == 3 and "preds.json" in stderr and "match" in stderr


def test_bad_options_are_usage_errors(run_cli, synth_dir, tmp_path):
    code, _, stderr = run_cli("model-fruits", *_folder_args(synth_dir), "--out", tmp_path / "f.json",
                              "--method", "magic")
    assert code == 2 and "--method" in stderr
    code, _, stderr = run_cli("model-fruits", *_folder_args(synth_dir), "--out", tmp_path / "f.json",
                              "--radius-range", "big")
    assert code == 2 and "--radius-range" in stderr
    code, _, stderr = run_cli("model-fruits", *_folder_args(synth_dir), "--out", tmp_path / "f.json",
                              "--orient-map", "sideways")
    assert code == 2 and "--orient-map" in stderr
    code, _, stderr = run_cli("model-fruits", *_folder_args(synth_dir), "--out", tmp_path / "f.json",
                              "--silhouette-px", "0")
    assert code == 2 and "--silhouette-px" in stderr


def test_help_has_an_example(run_cli):
    code, stdout, _ = run_cli("model-fruits", "--help")
    assert code == 0 and "Example" in stdout and "--predictions" in stdout
