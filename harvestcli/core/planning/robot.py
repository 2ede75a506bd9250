"""robot.yaml (SPEC §2, the plan input): loading and validation. Every error names the file and the key.

Keys (metres, radians; transforms as a 4x4 row-major matrix or `{xyz: [x, y, z], quat_xyzw: [x, y, z, w]}`):

    arm                 ur5 (built-in analytic kinematics) | none (no kinematics: reach_m and workspace only)
    base_frame          name of the base frame (default base); plan.json's frame_id
    ee_frame            the flange frame (default tool0); gripper_frame (gripper); camera_frame (default: the
                        fruits file's frame_id)
    T_base_ee           the flange pose when the frames were taken: one for all frames, and/or per frame under
    frames              {FRAME_KEY: {T_base_ee: ...}} (as `harvest synth` writes); a frame key missing there
                        takes the top-level T_base_ee
    tf_topic            instead: read T_base_ee from this topic (tf2_msgs/TFMessage, foxglove.FrameTransforms) of
    recording           the recording (a path relative to robot.yaml, or `harvest plan --recording`) at each
                        frame's stamp; /tf_static is read too. T_ee_gripper / T_gripper_camera may then come
                        from the recording as well when they are not given here.
    T_ee_gripper        the gripper's tip frame (z = approach direction) in the flange frame
    T_gripper_camera    the camera optical frame in the gripper frame
    T_base_arm          the arm's kinematic (DH) base in the base frame (default identity)
    observe_distance_m  the camera stops this far from the fruit centre, on its approach axis (default 0.4)
    approach_distance_m pre-grasp: the gripper tip this far from the fruit's surface on the axis (default 0.1)
    grasp_offset_m      grasp: the gripper tip this far short of the fruit centre (default 0: at the centre)
    gripper_radius_m    radius of the capsule swept by the gripper (default 0.04)
    gripper_length_m    length of the gripper body behind its tip (default: |translation of T_ee_gripper|)
    home_joints         6 joint angles (ur5; default the UR5 home [0, -π/2, π/2, -π/2, -π/2, 0])
    joint_limits_rad    6 pairs [low, high] (default ±2π each)
    workspace           {min_m: [x, y, z], max_m: [x, y, z]} in the base frame: grasp, pre-grasp and observation
                        positions must lie inside (default: no limit)
    reach_m             arm: none: positions farther than this from the base origin are unreachable
    approach_cone_rad   alternative approaches lie within this angle of the fruit's axis (default π/3)
    return_home         true (default, as the thesis's robot): home after each pick
"""

from __future__ import annotations

import difflib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import GeometryError, InputError
from harvestcli.core.geometry.transforms import transform_from_any
from harvestcli.core.planning.ur5 import DEFAULT_JOINT_LIMITS_RAD
from harvestcli.core.records import MAX_MAGNITUDE, sane_number

UR5_HOME_JOINTS_RAD = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
ARMS = ("ur5", "none")
KNOWN_KEYS = frozenset({
    "arm", "base_frame", "ee_frame", "gripper_frame", "camera_frame", "T_base_ee", "frames", "tf_topic",
    "recording", "T_ee_gripper", "T_gripper_camera", "T_base_arm", "observe_distance_m", "approach_distance_m",
    "grasp_offset_m", "gripper_radius_m", "gripper_length_m", "home_joints", "joint_limits_rad", "workspace",
    "reach_m", "approach_cone_rad", "return_home", "description", "name",
})


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """A validated robot.yaml. Transforms are (4, 4) float64; `frame_poses` maps frame key → T_base_ee."""

    path: Path | None
    arm: str
    base_frame: str = "base"
    ee_frame: str = "tool0"
    gripper_frame: str = "gripper"
    camera_frame: str | None = None
    T_base_ee: np.ndarray | None = None
    frame_poses: dict[str, np.ndarray] = field(default_factory=dict)
    tf_topic: str | None = None
    recording: Path | None = None
    T_ee_gripper: np.ndarray | None = None
    T_gripper_camera: np.ndarray | None = None
    T_base_arm: np.ndarray = field(default_factory=lambda: np.eye(4))
    observe_distance_m: float = 0.4
    approach_distance_m: float = 0.1
    grasp_offset_m: float = 0.0
    gripper_radius_m: float = 0.04
    gripper_length_m: float = 0.15
    home_joints: np.ndarray = field(default_factory=lambda: np.array(UR5_HOME_JOINTS_RAD))
    joint_limits_rad: np.ndarray = field(default_factory=lambda: DEFAULT_JOINT_LIMITS_RAD.copy())
    workspace_min_m: np.ndarray | None = None
    workspace_max_m: np.ndarray | None = None
    reach_m: float | None = None
    approach_cone_rad: float = math.pi / 3
    return_home: bool = True

    @property
    def T_ee_camera(self) -> np.ndarray:
        if self.T_ee_gripper is None or self.T_gripper_camera is None:
            raise GeometryError("T_ee_gripper and T_gripper_camera are not known yet")
        return self.T_ee_gripper @ self.T_gripper_camera


class _Reader:
    def __init__(self, path: Path | None, data: dict[str, Any]) -> None:
        self.path, self.data = path, data

    def fail(self, key: str, problem: str) -> InputError:
        return InputError(self.path, f"key {key}: {problem}")

    def number(self, key: str, default: float | None, *, positive: bool = False, min_value: float | None = None,
               max_value: float | None = None) -> float | None:
        value = self.data.get(key, default)
        if value is None:
            return None
        if not sane_number(value):
            raise self.fail(key, f"must be a finite number within ±{MAX_MAGNITUDE:g}, got {value!r}")
        value = float(value)
        if positive and value <= 0:
            raise self.fail(key, f"must be > 0, got {value}")
        if min_value is not None and value < min_value:
            raise self.fail(key, f"must be >= {min_value}, got {value}")
        if max_value is not None and value > max_value:
            raise self.fail(key, f"must be <= {max_value:.6g}, got {value}")
        return value

    def text(self, key: str, default: str | None) -> str | None:
        value = self.data.get(key, default)
        if value is None:
            return None
        if not isinstance(value, str) or not value.strip():
            raise self.fail(key, f"must be a non-empty string, got {value!r}")
        return value.strip()

    def transform(self, key: str, value: Any = None, *, where: str | None = None) -> np.ndarray | None:
        value = self.data.get(key) if value is None else value
        if value is None:
            return None
        try:
            return transform_from_any(value, name=key)
        except (GeometryError, TypeError, ValueError) as err:
            raise self.fail(where or key, f"not a transform ({' '.join(str(err).split())}); give a 4x4 "
                                          "row-major matrix or {xyz: [x, y, z], quat_xyzw: [x, y, z, w]}") from None

    def vector(self, key: str, value: Any, n: int) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(key, f"must be {n} numbers, got {value!r}") from None
        if arr.shape != (n,) or not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > MAX_MAGNITUDE):
            raise self.fail(key, f"must be {n} finite numbers within ±{MAX_MAGNITUDE:g}, got {value!r}")
        return arr


def load_robot(path: str | os.PathLike[str]) -> RobotConfig:
    """Read and validate robot.yaml; InputError (exit 3) naming the file and key for anything wrong."""
    from harvestcli.core.io.documents import load_document

    p = Path(path)
    data = load_document(p, syntax="yaml", yaml_label="not valid YAML", yaml_whole=True)
    if not isinstance(data, dict):
        raise InputError(p, "must be a YAML mapping of robot settings (arm, T_base_ee, T_ee_gripper, ...)")
    return robot_from_dict(data, path=p)


def robot_from_dict(data: dict[str, Any], *, path: Path | None = None) -> RobotConfig:
    """Validate a robot.yaml mapping (see the module docstring)."""
    r = _Reader(path, data)
    unknown = sorted(str(k) for k in data if k not in KNOWN_KEYS)
    if unknown:
        hints = []
        for k in unknown:
            close = difflib.get_close_matches(k, sorted(KNOWN_KEYS), n=1)
            hints.append(f"{k} (did you mean {close[0]}?)" if close else k)
        raise InputError(path, f"unknown key {', '.join(hints)}; known keys: {', '.join(sorted(KNOWN_KEYS))}")
    arm = data.get("arm")
    if arm is None:
        raise r.fail("arm", "missing: give arm: ur5 (built-in kinematics) or arm: none")
    if not isinstance(arm, str) or arm.strip().lower() not in ARMS:
        raise r.fail("arm", f"must be ur5 or none, got {arm!r}")
    arm = arm.strip().lower()

    frames_raw = data.get("frames") or {}
    if not isinstance(frames_raw, dict):
        raise r.fail("frames", "must map frame keys to {T_base_ee: ...}")
    frame_poses: dict[str, np.ndarray] = {}
    for key, entry in frames_raw.items():
        where = f"frames.{key}.T_base_ee"
        if not isinstance(entry, dict) or "T_base_ee" not in entry:
            raise r.fail(f"frames.{key}", "must be a mapping with T_base_ee")
        frame_poses[str(key)] = r.transform("T_base_ee", entry["T_base_ee"], where=where)  # type: ignore[assignment]

    tf_topic = r.text("tf_topic", None)
    recording = data.get("recording")
    rec_path: Path | None = None
    if recording is not None:
        if not isinstance(recording, str) or not recording.strip():
            raise r.fail("recording", f"must be a path, got {recording!r}")
        rec_path = Path(recording)
        if not rec_path.is_absolute() and path is not None:
            rec_path = path.parent / rec_path
    T_base_ee = r.transform("T_base_ee")
    if T_base_ee is None and not frame_poses and tf_topic is None:
        raise r.fail("T_base_ee", "missing: give T_base_ee, frames: {KEY: {T_base_ee}} or tf_topic (+ recording) "
                                  "so the camera pose of each frame is known")
    T_ee_gripper = r.transform("T_ee_gripper")
    T_gripper_camera = r.transform("T_gripper_camera")
    if tf_topic is None:
        for key, value in (("T_ee_gripper", T_ee_gripper), ("T_gripper_camera", T_gripper_camera)):
            if value is None:
                raise r.fail(key, "missing (a 4x4 matrix or {xyz, quat_xyzw}); it is needed to compose "
                                  "T_base_fruit = T_base_ee · T_ee_gripper · T_gripper_camera · T_camera_fruit")

    home = r.vector("home_joints", data.get("home_joints", UR5_HOME_JOINTS_RAD), 6)
    limits_raw = data.get("joint_limits_rad")
    limits = DEFAULT_JOINT_LIMITS_RAD.copy()
    if limits_raw is not None:
        try:
            limits = np.asarray(limits_raw, dtype=np.float64)
        except (TypeError, ValueError):
            raise r.fail("joint_limits_rad", f"must be 6 pairs [low, high], got {limits_raw!r}") from None
        if limits.shape != (6, 2) or not np.all(np.isfinite(limits)) or np.any(limits[:, 0] >= limits[:, 1]):
            raise r.fail("joint_limits_rad", f"must be 6 pairs [low, high] with low < high, got {limits_raw!r}")
    if arm == "ur5" and np.any((home < limits[:, 0] - 1e-9) | (home > limits[:, 1] + 1e-9)):
        raise r.fail("home_joints", f"{home.tolist()} lies outside joint_limits_rad {limits.tolist()}")

    ws = data.get("workspace")
    ws_min = ws_max = None
    if ws is not None:
        if not isinstance(ws, dict) or "min_m" not in ws or "max_m" not in ws:
            raise r.fail("workspace", "must be {min_m: [x, y, z], max_m: [x, y, z]} in the base frame")
        ws_min = r.vector("workspace.min_m", ws["min_m"], 3)
        ws_max = r.vector("workspace.max_m", ws["max_m"], 3)
        if np.any(ws_min >= ws_max):
            raise r.fail("workspace", f"min_m {ws_min.tolist()} must be below max_m {ws_max.tolist()} on every axis")

    T_base_arm = r.transform("T_base_arm")
    default_length = float(np.linalg.norm(T_ee_gripper[:3, 3])) if T_ee_gripper is not None else 0.15
    return_home = data.get("return_home", True)
    if not isinstance(return_home, bool):
        raise r.fail("return_home", f"must be true or false, got {return_home!r}")
    return RobotConfig(
        path=path, arm=arm,
        base_frame=r.text("base_frame", "base"), ee_frame=r.text("ee_frame", "tool0"),  # type: ignore[arg-type]
        gripper_frame=r.text("gripper_frame", "gripper"), camera_frame=r.text("camera_frame", None),  # type: ignore[arg-type]
        T_base_ee=T_base_ee, frame_poses=frame_poses, tf_topic=tf_topic, recording=rec_path,
        T_ee_gripper=T_ee_gripper, T_gripper_camera=T_gripper_camera,
        T_base_arm=np.eye(4) if T_base_arm is None else T_base_arm,
        observe_distance_m=r.number("observe_distance_m", 0.4, positive=True),  # type: ignore[arg-type]
        approach_distance_m=r.number("approach_distance_m", 0.1, min_value=0.0),  # type: ignore[arg-type]
        grasp_offset_m=r.number("grasp_offset_m", 0.0),  # type: ignore[arg-type]
        gripper_radius_m=r.number("gripper_radius_m", 0.04, min_value=0.0),  # type: ignore[arg-type]
        gripper_length_m=r.number("gripper_length_m", default_length, min_value=0.0),  # type: ignore[arg-type]
        home_joints=home, joint_limits_rad=limits, workspace_min_m=ws_min, workspace_max_m=ws_max,
        reach_m=r.number("reach_m", None, positive=True),
        approach_cone_rad=r.number("approach_cone_rad", math.pi / 3, min_value=0.0, max_value=math.pi / 2),  # type: ignore[arg-type]
        return_home=return_home,
    )


__all__ = ["ARMS", "RobotConfig", "UR5_HOME_JOINTS_RAD", "load_robot", "robot_from_dict"]
