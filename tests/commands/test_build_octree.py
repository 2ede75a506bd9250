"""`harvest build-octree` on a tiny synthetic set: outputs, modes, poses (robot.yaml and /tf), errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from harvestcli.core.octree import tree as ot


@pytest.fixture(scope="module")
def synth_sets(tmp_path_factory):
    from harvestcli.core.synth import SynthConfig, run_synth

    root = tmp_path_factory.mktemp("synth")
    out = {}
    for fmt in ("folder", "mcap"):
        cfg = SynthConfig(frames=2, seed=5, format=fmt, width=160, height=120, distance_m=(0.5, 0.7))
        run_synth(cfg, root / fmt)
        out[fmt] = root / fmt
    return out


def folder_args(d: Path) -> list[str]:
    return [str(d / "annotations.json"), "--predictions", str(d / "annotations.json"), "--depth-dir",
            str(d / "depth"), "--intrinsics", str(d / "camera.yaml"), "--no-progress"]


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def test_one_frame_writes_every_output(run_cli, synth_sets, tmp_path):
    d = synth_sets["folder"]
    out = tmp_path / "ws"
    code, stdout, stderr = run_cli("build-octree", *folder_args(d), "--limit", "1", "--min-points", "5",
                                   "--out", out, "--mcap-out", tmp_path / "scene.mcap", "--json")
    assert code == 0, stderr
    summary = last_json(stdout)
    assert summary["frames"] == 1 and summary["occupied"] > 0 and summary["obstacles"] > 0
    doc = json.loads((out / "octree.json").read_text())
    for key in ("frame_id", "voxel_size_m", "min_points", "clearance_m", "voxels", "obstacles"):
        assert key in doc
    assert doc["voxel_size_m"] == 0.05 and doc["min_points"] == 5 and doc["clearance_m"] == 0.1
    v = doc["voxels"][0]
    assert set(v) == {"center_m", "size_m", "count", "class"} and v["class"] in ("branch", "leaf", "other")
    assert all(x["count"] >= 5 for x in doc["voxels"])
    assert {"id", "class", "min_m", "max_m"} <= set(doc["obstacles"][0])
    assert len(doc["obstacles"]) < len(doc["voxels"])
    # every voxel lies inside exactly one box of its class
    c = np.array([x["center_m"] for x in doc["voxels"]])
    inside = np.zeros(len(c), int)
    for b in doc["obstacles"]:
        hit = np.all((c > np.array(b["min_m"])) & (c < np.array(b["max_m"])), axis=1)
        assert all(doc["voxels"][i]["class"] == b["class"] for i in np.flatnonzero(hit))
        inside += hit
    assert np.all(inside == 1)
    # the .bt holds the same occupied leaves as the JSON
    tree = ot.read_bt((out / "octree.bt").read_bytes())
    assert np.allclose(np.sort(tree.centers_m[tree.occupied], axis=0), np.sort(c, axis=0), atol=1e-6)
    for name, n in (("octree.ply", len(c)), ("cloud.ply", None)):
        head = (out / name).read_bytes()[:400].decode("ascii", errors="replace")
        assert head.startswith("ply\nformat binary_little_endian 1.0")
        if n is not None:
            assert f"element vertex {n}\n" in head
    assert yaml.safe_load((out / "args.yaml").read_text())["min_points"] == 5
    # the MCAP log holds one SceneUpdate with the boxes
    from mcap.reader import make_reader

    with open(tmp_path / "scene.mcap", "rb") as fh:
        msgs = list(make_reader(fh).iter_messages())
    assert len(msgs) == 1 and msgs[0][0].name == "foxglove.SceneUpdate" and msgs[0][1].message_encoding == "json"
    scene = json.loads(msgs[0][2].data)
    cubes = next(e for e in scene["entities"] if e["id"] == "obstacles")["cubes"]
    assert len(cubes) == len(doc["obstacles"])


def test_fruits_file_sets_the_clearance_spheres(run_cli, synth_sets, tmp_path):
    d = synth_sets["folder"]
    base = ["build-octree", *folder_args(d), "--limit", "1", "--min-points", "5", "--json"]
    code, stdout, _ = run_cli(*base, "--out", tmp_path / "none", "--clearance", "0")
    assert code == 0
    voxels = json.loads((tmp_path / "none" / "octree.json").read_text())["voxels"]
    target = np.array(voxels[len(voxels) // 2]["center_m"])
    key = json.loads((d / "annotations.json").read_text())["images"][0]["file_name"]
    fruits = {"frames": [{"key": key, "stamp_ns": 0, "frame_id": "camera", "intrinsics": {}, "fruits": [
        {"id": 1, "annotation_id": 1, "status": "ok", "reason": "", "center_m": target.tolist(), "radius_m": 0.01},
        {"id": 2, "annotation_id": 2, "status": "rejected", "reason": "few points", "center_m": [0, 0, 0.5],
         "radius_m": 0.5}]}]}
    (tmp_path / "fruits.json").write_text(json.dumps(fruits))
    code, stdout, stderr = run_cli(*base, "--out", tmp_path / "f", "--clearance", "0.0", "--fruits",
                                   tmp_path / "fruits.json")
    assert code == 0, stderr
    doc = json.loads((tmp_path / "f" / "octree.json").read_text())
    assert [f["source"] for f in doc["fruits"]] == ["fruits"]
    assert doc["n_removed_by_clearance"] == 1  # only the voxel holding the (tiny) fruit
    assert not any(np.allclose(v["center_m"], target) for v in doc["voxels"])


def test_poses_from_robot_yaml_and_from_tf_agree(run_cli, synth_sets, tmp_path):
    folder, rec = synth_sets["folder"], synth_sets["mcap"]
    code, out1, err = run_cli("build-octree", *folder_args(folder), "--poses", folder / "robot.yaml",
                              "--min-points", "5", "--out", tmp_path / "a", "--json")
    assert code == 0, err
    code, out2, err = run_cli("build-octree", rec / "recording.mcap", "--predictions", rec / "annotations.json",
                              "--poses", "tf", "--min-points", "5", "--out", tmp_path / "b", "--json", "--no-progress")
    assert code == 0, err
    assert last_json(out1)["frames"] == 2 and last_json(out1)["occupied"] == last_json(out2)["occupied"] > 0
    assert (tmp_path / "a" / "octree.bt").read_bytes() == (tmp_path / "b" / "octree.bt").read_bytes()
    assert json.loads((tmp_path / "b" / "octree.json").read_text())["frame_id"] == "base"


def test_logodds_mode_has_free_space_and_per_frame_mode(run_cli, synth_sets, tmp_path):
    d = synth_sets["folder"]
    code, stdout, err = run_cli("build-octree", *folder_args(d), "--poses", d / "robot.yaml", "--mode", "logodds",
                                "--min-points", "5", "--out", tmp_path / "lo", "--json")
    assert code == 0, err
    doc = json.loads((tmp_path / "lo" / "octree.json").read_text())
    assert doc["mode"] == "logodds" and doc["n_free"] > doc["n_occupied"] > 0
    tree = ot.read_bt((tmp_path / "lo" / "octree.bt").read_bytes())
    assert (~tree.occupied).sum() >= doc["n_free"]  # pruned free nodes expand to at least as many leaves
    code, stdout, err = run_cli("build-octree", *folder_args(d), "--per-frame", "--min-points", "5",
                                "--out", tmp_path / "pf", "--json")
    assert code == 0, err
    index = json.loads((tmp_path / "pf" / "frames.json").read_text())["frames"]
    assert len(index) == 2
    for item in index:
        assert (tmp_path / "pf" / item["dir"] / "octree.bt").is_file()


def test_bad_input_and_usage(run_cli, synth_sets, tmp_path):
    d = synth_sets["folder"]
    code, _, err = run_cli("build-octree", *folder_args(d), "--out", tmp_path / "x")
    assert code == 2 and "--poses" in err and "--per-frame" in err
    code, _, err = run_cli("build-octree", *folder_args(d)[:1], "--predictions", tmp_path / "missing.json",
                           "--depth-dir", d / "depth", "--intrinsics", d / "camera.yaml", "--out", tmp_path / "x")
    assert code == 3 and "missing.json" in err
    # a data set without depth (a COCO JSON beside depth/ would use it: copy the colour frames alone)
    no_depth = tmp_path / "no_depth"
    shutil.copytree(d / "color", no_depth / "color")
    shutil.copy(d / "annotations.json", no_depth / "annotations.json")
    code, _, err = run_cli("build-octree", no_depth / "annotations.json", "--predictions", d / "annotations.json",
                           "--intrinsics", d / "camera.yaml", "--limit", "1", "--out", tmp_path / "x")
    assert code == 3 and "depth" in err
    code, _, err = run_cli("build-octree", *folder_args(d), "--limit", "1", "--mode", "bayes", "--out", tmp_path / "x")
    assert code == 2 and "--mode" in err
    assert "Traceback" not in err
