import json

import numpy as np
import pytest
import yaml


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    from harvestcli.core.synth import SynthConfig, run_synth

    out = tmp_path_factory.mktemp("synth")
    run_synth(SynthConfig(frames=2, width=160, height=120, seed=0), out)
    return out


@pytest.fixture(scope="module")
def synth_ros2(tmp_path_factory):
    from harvestcli.core.synth import SynthConfig, run_synth

    out = tmp_path_factory.mktemp("synth_ros2")
    run_synth(SynthConfig(frames=2, width=160, height=120, seed=0, format="ros2"), out)
    return out


def _octree(path, synth_dir, *, key=True):
    """Obstacle boxes in the camera frame of frame 0: one on the approach of its first fruit, one far away."""
    fr = json.loads((synth_dir / "fruits_gt.json").read_text())["frames"][0]
    f = fr["fruits"][0]
    c, a = np.array(f["center_m"]), np.array(f["T_camera_fruit"])[:3, 2]
    p = c - a * (f["radius_m"] + 0.05)
    doc = {"frame_id": fr["frame_id"], "voxel_size_m": 0.05, "obstacles": [
        {"id": 0, "class": "leaf", "min_m": (p - 0.02).tolist(), "max_m": (p + 0.02).tolist()},
        {"id": 1, "class": "branch", "min_m": [5, 5, 5], "max_m": [5.1, 5.1, 5.1]}]}
    if key:
        doc["frames"] = [fr["key"]]
    path.write_text(json.dumps(doc))
    return path


def test_plan_on_synth_output(run_cli, synth_dir, tmp_path):
    octree = _octree(tmp_path / "octree.json", synth_dir)
    out, mcap_out = tmp_path / "plan.json", tmp_path / "plan.mcap"
    code, stdout, stderr = run_cli("plan", "--fruits", synth_dir / "fruits_gt.json", "--robot", synth_dir / "robot.yaml",
                                   "--obstacles", octree, "--out", out, "--mcap-out", mcap_out, "--json",
                                   "--no-progress")
    assert code == 0, stderr
    summary = json.loads(stdout.strip().splitlines()[-1])
    doc = json.loads(out.read_text())
    gt = json.loads((synth_dir / "fruits_gt.json").read_text())
    n_fruits = sum(len(f["fruits"]) for f in gt["frames"])
    assert doc["frame_id"] == "base" and len(doc["picks"]) == n_fruits == summary["fruits"]
    assert summary["planned"] + summary["skipped"] == n_fruits and summary["planned"] > 0
    assert summary["obstacles"] == 2 and "path_length_rad" in summary
    planned = [p for p in doc["picks"] if p["status"] == "planned"]
    assert sorted(p["order"] for p in planned) == list(range(1, len(planned) + 1))
    for p in planned:
        assert len(p["ik_joints_rad"]) == 6 and p["collision"] is False and p["blocked_by"] == []
        assert np.array(p["T_base_grasp"]).shape == (4, 4)
    for p in doc["picks"]:
        if p["status"] == "skipped":
            assert p["reason"] and p["order"] is None
    first = next(p for p in doc["picks"] if p["key"] == gt["frames"][0]["key"] and p["fruit_id"] == 1)
    assert first["own_blocked_by"] == [0]
    # the base-frame fruit pose follows the chain exactly
    robot = yaml.safe_load((synth_dir / "robot.yaml").read_text())
    T = (np.array(robot["frames"][first["key"]]["T_base_ee"]) @ np.array(robot["T_ee_gripper"])
         @ np.array(robot["T_gripper_camera"]) @ np.array(gt["frames"][0]["fruits"][0]["T_camera_fruit"]))
    assert np.allclose(first["T_base_fruit"], T, atol=1e-8)
    # the Foxglove scene
    from mcap.reader import make_reader

    with open(mcap_out, "rb") as fh:
        msgs = list(make_reader(fh).iter_messages())
    assert len(msgs) == 1
    schema, channel, message = msgs[0]
    assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "jsonschema"
    assert channel.message_encoding == "json"
    scene = json.loads(message.data)
    ids = {e["id"] for e in scene["entities"]}
    assert {"obstacles", "fruits", "approaches", "observe_poses"} <= ids
    ent = {e["id"]: e for e in scene["entities"]}
    assert len(ent["obstacles"]["cubes"]) == 2 and len(ent["fruits"]["spheres"]) == n_fruits
    assert len(ent["observe_poses"]["arrows"]) == 3 * len(planned)


def test_plan_table_and_no_obstacles(run_cli, synth_dir, tmp_path):
    code, stdout, stderr = run_cli("plan", "--fruits", synth_dir / "fruits_gt.json", "--robot",
                                   synth_dir / "robot.yaml", "--out", tmp_path / "p.json", "--no-progress")
    assert code == 0, stderr
    assert "fruits planned" in stdout and "planned" in stdout
    assert json.loads((tmp_path / "p.json").read_text())["summary"]["obstacles"] == 0


def test_bad_robot_yaml_exit_3_naming_the_key(run_cli, synth_dir, tmp_path):
    robot = yaml.safe_load((synth_dir / "robot.yaml").read_text())
    robot["T_gripper_camera"] = {"xyz": [0, 0, 0]}
    bad = tmp_path / "robot.yaml"
    bad.write_text(yaml.safe_dump(robot))
    code, _, stderr = run_cli("plan", "--fruits", synth_dir / "fruits_gt.json", "--robot", bad,
                              "--out", tmp_path / "p.json")
    assert code == 3 and "key T_gripper_camera" in stderr and str(bad) in stderr
    assert not (tmp_path / "p.json").exists()
    code, _, stderr = run_cli("plan", "--fruits", synth_dir / "fruits_gt.json", "--robot", synth_dir / "robot.yaml",
                              "--obstacles", tmp_path / "none.json", "--out", tmp_path / "p.json")
    assert code == 3 and "none.json" in stderr


def test_camera_frame_obstacles_need_a_frame_key(run_cli, synth_dir, tmp_path):
    octree = _octree(tmp_path / "octree.json", synth_dir, key=False)
    code, _, stderr = run_cli("plan", "--fruits", synth_dir / "fruits_gt.json", "--robot", synth_dir / "robot.yaml",
                              "--obstacles", octree, "--out", tmp_path / "p.json")
    assert code == 3 and "octree.json" in stderr and "key" in stderr


def test_tf_topic_gives_the_same_poses(run_cli, synth_ros2, tmp_path):
    robot = yaml.safe_load((synth_ros2 / "robot.yaml").read_text())
    out_yaml = tmp_path / "yaml.json"
    code, _, stderr = run_cli("plan", "--fruits", synth_ros2 / "fruits_gt.json", "--robot", synth_ros2 / "robot.yaml",
                              "--out", out_yaml, "--no-progress")
    assert code == 0, stderr
    for k in ("frames", "T_base_ee", "T_ee_gripper", "T_gripper_camera"):
        robot.pop(k)
    robot.update({"tf_topic": "/tf", "recording": str(synth_ros2 / "recording"), "gripper_frame": "gripper"})
    tf_robot = tmp_path / "robot_tf.yaml"
    tf_robot.write_text(yaml.safe_dump(robot))
    out_tf = tmp_path / "tf.json"
    code, _, stderr = run_cli("plan", "--fruits", synth_ros2 / "fruits_gt.json", "--robot", tf_robot,
                              "--out", out_tf, "--no-progress")
    assert code == 0, stderr
    a, b = json.loads(out_yaml.read_text()), json.loads(out_tf.read_text())
    assert [p["status"] for p in a["picks"]] == [p["status"] for p in b["picks"]]
    for pa, pb in zip(a["picks"], b["picks"]):
        assert np.allclose(pa["T_base_fruit"], pb["T_base_fruit"], atol=1e-6)


def test_frames_missing_from_robot_yaml_are_counted_and_noted(run_cli, synth_dir, tmp_path):
    """robot.yaml lists per-frame poses, the fruits come from frames it does not list: they are planned with
    the top-level T_base_ee, and the summary and the table's footer say how many."""
    fruits = json.loads((synth_dir / "fruits_gt.json").read_text())
    for fr in fruits["frames"]:
        fr["key"] = "other/" + fr["key"].replace("/", "_")
    (tmp_path / "fruits.json").write_text(json.dumps(fruits))
    out = tmp_path / "plan.json"
    args = ["plan", "--fruits", tmp_path / "fruits.json", "--robot", synth_dir / "robot.yaml", "--out", out,
            "--no-progress"]
    code, stdout, stderr = run_cli(*args, "--json")
    assert code == 0, stderr
    assert json.loads(stdout.strip().splitlines()[-1])["frames_posed_by_fallback"] == len(fruits["frames"])
    code, stdout, stderr = run_cli(*args, "--overwrite")  # the same plan.json again, on purpose
    assert code == 0 and "not listed under robot.yaml's frames:" in stdout
    code, stdout, _ = run_cli("plan", "--fruits", synth_dir / "fruits_gt.json", "--robot", synth_dir / "robot.yaml",
                              "--out", out, "--no-progress", "--json", "--overwrite")
    assert json.loads(stdout.strip().splitlines()[-1])["frames_posed_by_fallback"] == 0
