import math

import numpy as np
import pytest
import yaml

from harvestcli.core.errors import InputError
from harvestcli.core.planning import load_robot

GOOD = {
    "arm": "ur5",
    "T_ee_gripper": {"xyz": [0, 0, 0.15], "quat_xyzw": [0, 0, 0, 1]},
    "T_gripper_camera": [[1, 0, 0, 0], [0, 1, 0, -0.07], [0, 0, 1, -0.06], [0, 0, 0, 1]],
    "T_base_ee": [[0, 0, 1, -0.2], [-1, 0, 0, 0], [0, -1, 0, 0.5], [0, 0, 0, 1]],
    "frames": {"color/000000.png": {"T_base_ee": {"xyz": [0.1, 0, 0.4], "quat_xyzw": [0, 0, 0, 1]}}},
    "observe_distance_m": 0.4, "approach_distance_m": 0.1,
    "home_joints": [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0],
    "workspace": {"min_m": [-0.9, -0.9, -0.3], "max_m": [0.9, 0.9, 1.0]},
}


def _write(tmp_path, data):
    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(data), encoding="utf-8")
    return p


def test_good_robot_yaml(tmp_path):
    r = load_robot(_write(tmp_path, GOOD))
    assert r.arm == "ur5" and r.base_frame == "base" and r.ee_frame == "tool0"
    assert np.allclose(r.T_ee_gripper[:3, 3], [0, 0, 0.15])
    assert np.allclose(r.frame_poses["color/000000.png"][:3, 3], [0.1, 0, 0.4])
    assert r.gripper_length_m == pytest.approx(0.15)  # default: the tool's length
    assert r.approach_cone_rad == pytest.approx(math.pi / 3) and r.return_home is True
    assert np.allclose(r.workspace_min_m, [-0.9, -0.9, -0.3])


@pytest.mark.parametrize("change, key", [
    ({"arm": "kuka"}, "arm"),
    ({"arm": None}, "arm"),
    ({"T_ee_gripper": [[1, 0, 0], [0, 1, 0]]}, "T_ee_gripper"),
    ({"T_gripper_camera": {"xyz": [0, 0, 0]}}, "T_gripper_camera"),
    ({"T_gripper_camera": None}, "T_gripper_camera"),
    ({"frames": {"a.png": {"T_base_ee": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}}, "frames.a.png.T_base_ee"),
    ({"observe_distance_m": -1}, "observe_distance_m"),
    ({"observe_distance_m": "far"}, "observe_distance_m"),
    ({"home_joints": [0, 1, 2]}, "home_joints"),
    ({"workspace": {"min_m": [1, 1, 1], "max_m": [0, 0, 0]}}, "workspace"),
    ({"joint_limits_rad": [[0, 1]] * 5}, "joint_limits_rad"),
    ({"return_home": "yes"}, "return_home"),
])
def test_bad_key_is_named(tmp_path, change, key):
    data = dict(GOOD)
    for k, v in change.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    path = _write(tmp_path, data)
    with pytest.raises(InputError) as err:
        load_robot(path)
    assert str(path) in str(err.value) and f"key {key}" in str(err.value)
    assert err.value.exit_code == 3


def test_no_pose_at_all_and_unknown_key(tmp_path):
    data = {k: v for k, v in GOOD.items() if k not in ("T_base_ee", "frames")}
    with pytest.raises(InputError, match="key T_base_ee: missing"):
        load_robot(_write(tmp_path, data))
    with pytest.raises(InputError, match=r"observe_distance \(did you mean observe_distance_m\?\)"):
        load_robot(_write(tmp_path, {**GOOD, "observe_distance": 0.3}))
    (tmp_path / "bad.yaml").write_text("arm: [ur5\n", encoding="utf-8")
    with pytest.raises(InputError, match="not valid YAML"):
        load_robot(tmp_path / "bad.yaml")
    with pytest.raises(InputError, match="no such file"):
        load_robot(tmp_path / "missing.yaml")


def test_synth_robot_yaml_loads(tmp_path):
    from harvestcli.core.synth.robot import T_EE_GRIPPER, robot_yaml

    p = tmp_path / "robot.yaml"
    p.write_text(yaml.safe_dump(robot_yaml({"color/000000.png": np.eye(4)})), encoding="utf-8")
    r = load_robot(p)
    assert np.allclose(r.T_ee_gripper, T_EE_GRIPPER) and r.reach_m == pytest.approx(0.85)
    assert "color/000000.png" in r.frame_poses
