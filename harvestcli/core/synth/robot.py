"""A plausible UR5 set-up for the synthetic frames: gripper on the flange, camera on the gripper looking forward.

Frames: `base` (UR5 base: x forward towards the tree row, y left, z up), `tool0` (the flange, `ee`), `gripper`
(the gripper's tip frame, z = approach direction) and `camera_color_optical_frame` (x right, y down, z forward).

    T_ee_gripper      the gripper tip 0.15 m out along the flange's z axis, same axes
    T_gripper_camera  the camera 0.07 m above the gripper (gripper -y) and 0.06 m behind its tip, same axes
    T_base_ee         per frame: the flange looking along base +x, its x axis along base -y (so the camera's
                      x points right and y down), a few degrees of yaw and pitch; placed so the canopy of the
                      frame lies about 0.65 m ahead of the base, within the UR5's 0.85 m reach. The flange stays
                      within 0.45 m of the base, so when the canopy is more than ~0.75 m from the camera the fruit
                      are beyond reach from that pose (the platform would drive closer): `plan` then skips them.
    T_base_arm        the arm's kinematic (DH) base turned by pi about z: the UR5's home pose, whose flange lies
                      at -x of the DH base, then lies at +x of `base`, over the side of the tree row (the home,
                      the arm's starting and returning pose, faces the trees).
"""

from __future__ import annotations

import math

import numpy as np

BASE_FRAME = "base"
EE_FRAME = "tool0"
GRIPPER_FRAME = "gripper"
UR5_HOME_JOINTS_RAD = [0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]
UR5_REACH_M = 0.85


def _translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


T_EE_GRIPPER = _translation(0.0, 0.0, 0.15)
T_GRIPPER_CAMERA = _translation(0.0, -0.07, -0.06)
T_BASE_ARM = np.array([[-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
# flange axes in the base frame: x = -y_base, y = -z_base, z = +x_base
R_BASE_EE_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def sample_T_base_ee(rng: np.random.Generator, *, canopy_distance_m: float) -> np.ndarray:
    """The flange pose of one frame (see the module docstring)."""
    yaw = math.radians(float(rng.uniform(-5.0, 5.0)))
    pitch = math.radians(float(rng.uniform(-4.0, 4.0)))
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    T = np.eye(4)
    T[:3, :3] = rz @ ry @ R_BASE_EE_FORWARD
    camera_ahead = T_EE_GRIPPER[2, 3] + T_GRIPPER_CAMERA[2, 3]  # camera lies this far along the flange z
    x = float(np.clip(0.65 - canopy_distance_m - camera_ahead, -0.40, 0.35))
    T[:3, 3] = (x, float(rng.uniform(-0.15, 0.15)), float(rng.uniform(0.25, 0.55)))
    return T


def matrix_list(T: np.ndarray, nd: int = 9) -> list[list[float]]:
    """A 4x4 matrix as row-major nested lists, rounded."""
    return [[round(float(v), nd) for v in row] for row in np.asarray(T)]


def robot_yaml(frames: dict[str, np.ndarray]) -> dict:
    """robot.yaml (SPEC §2, plan input): the fixed transforms, T_base_ee of the first frame, and one per frame."""
    first = next(iter(frames.values())) if frames else np.eye(4)
    return {
        "arm": "ur5",
        "base_frame": BASE_FRAME,
        "ee_frame": EE_FRAME,
        "camera_frame": "camera_color_optical_frame",
        "T_ee_gripper": matrix_list(T_EE_GRIPPER),
        "T_gripper_camera": matrix_list(T_GRIPPER_CAMERA),
        "T_base_ee": matrix_list(first),
        "T_base_arm": matrix_list(T_BASE_ARM),
        "observe_distance_m": 0.4,
        "approach_distance_m": 0.1,
        "home_joints": UR5_HOME_JOINTS_RAD,
        "reach_m": UR5_REACH_M,
        "workspace": {"min_m": [-0.9, -0.9, -0.3], "max_m": [0.9, 0.9, 1.0]},
        "frames": {key: {"T_base_ee": matrix_list(T)} for key, T in frames.items()},
    }
