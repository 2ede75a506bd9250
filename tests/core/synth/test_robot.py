"""The synthetic UR5 set-up: the arm's home faces the tree row, and the camera of every frame sees the canopy."""

from __future__ import annotations

import numpy as np

from harvestcli.core.planning import ur5
from harvestcli.core.planning.robot import UR5_HOME_JOINTS_RAD
from harvestcli.core.synth.robot import T_BASE_ARM, T_EE_GRIPPER, T_GRIPPER_CAMERA, robot_yaml, sample_T_base_ee


def test_home_faces_the_tree_row():
    # the row lies along base +x (the camera looks along +x); the home flange must be on that side of the base
    home = T_BASE_ARM @ ur5.forward(np.array(UR5_HOME_JOINTS_RAD))
    assert home[0, 3] > 0.3
    doc = robot_yaml({"k": np.eye(4)})
    assert np.allclose(np.array(doc["T_base_arm"]), T_BASE_ARM)


def test_camera_looks_along_base_x_at_the_canopy():
    rng = np.random.default_rng(0)
    for d in (0.3, 0.8, 1.5):
        T = sample_T_base_ee(rng, canopy_distance_m=d) @ T_EE_GRIPPER @ T_GRIPPER_CAMERA
        assert T[:3, 2] @ np.array([1.0, 0.0, 0.0]) > 0.98  # optical axis
        canopy = T @ np.array([0.0, 0.0, d, 1.0])
        if d < 0.9:  # the canopy about 0.65 m ahead of the base, within the UR5's reach
            assert abs(canopy[0] - 0.65) < 0.05
        else:  # the flange stays within 0.45 m of the base: a far canopy is beyond reach (plan skips its fruit)
            assert canopy[0] > 0.9
