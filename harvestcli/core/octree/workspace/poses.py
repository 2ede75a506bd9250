"""Camera poses for fusing frames (`build-octree --poses`): T_ref_camera of each frame at its stamp.

One robot and TF model for every command: robot.yaml is read by `planning.robot.load_robot` and posed by
`planning.inputs.PoseSource`, exactly as `harvest plan` does (per-frame T_base_ee, a fixed T_base_ee, or its
`tf_topic` read from the SOURCE recording); `--poses tf` looks T_base_camera up in the recording's /tf and
/tf_static through `io.recording.tf.TfBuffer`, which interpolates each edge at the frame's stamp (slerp for
rotations) and refuses to extrapolate far, as tf2 does.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import GeometryError, InputError


def _is_recording(source: Any) -> bool:
    return hasattr(source, "_open") and hasattr(source, "topics")


def _needs_recording(source: Any) -> InputError:
    return InputError(getattr(source, "path", None), "transforms from /tf need a recording (bag or MCAP) as SOURCE; "
                                                     "give --poses robot.yaml with frames instead")


class RobotPoses:
    """T_base_camera = T_base_ee · T_ee_camera from robot.yaml (the plan's reader and pose source)."""

    def __init__(self, path: str | os.PathLike[str], *, source: Any = None) -> None:
        from harvestcli.core.planning.inputs import PoseSource
        from harvestcli.core.planning.robot import load_robot

        self.robot = load_robot(path)
        self.frame_id = self.robot.base_frame
        recording = None
        if self.robot.tf_topic is not None:
            if _is_recording(source):
                recording = Path(source.path)  # the frames' own recording: their stamps are its stamps
            elif self.robot.recording is None:
                raise _needs_recording(source)
        self.poses = PoseSource(self.robot, recording=recording)
        self._prepared = False

    def T_ref_camera(self, key: str, stamp_ns: int, *, camera_frame: str) -> np.ndarray:
        if not self._prepared:  # T_ee_gripper / T_gripper_camera from the tf topic when robot.yaml leaves them out
            from harvestcli.core.planning.api import prepare_robot

            self.robot = prepare_robot(self.robot, self.poses, stamp_ns=stamp_ns, frame_id=camera_frame)
            self._prepared = True
        return self.poses.T_base_ee(key, stamp_ns) @ self.robot.T_ee_camera


class TfPoses:
    """T_base_camera straight from the recording's /tf (+ /tf_static) at each frame's stamp."""

    def __init__(self, source: Any, *, base_frame: str = "base") -> None:
        from harvestcli.core.io.recording.tf import read_tf

        if not _is_recording(source):
            raise _needs_recording(source)
        if not any(t.name.lstrip("/") in ("tf", "tf_static") for t in source.topics):
            raise InputError(source.path, "the recording has no /tf or /tf_static topic")
        self.tf = read_tf(source.path)
        self.frame_id = base_frame

    def T_ref_camera(self, key: str, stamp_ns: int, *, camera_frame: str) -> np.ndarray:
        base, camera = self.frame_id.lstrip("/"), camera_frame.lstrip("/")
        if not self.tf.connected(base, camera):
            raise InputError(self.tf.source, f"/tf holds no chain from {base!r} to {camera!r} (frames: "
                                             f"{', '.join(self.tf.frames)})")
        try:
            return self.tf.lookup(base, camera, stamp_ns)
        except GeometryError as err:
            raise InputError(self.tf.source, f"T_{base}_{camera} of frame {key} at stamp {stamp_ns}: {err}") from None


def camera_poses(poses: str, *, source: Any, base_frame: str = "base") -> RobotPoses | TfPoses:
    """`--poses`: 'tf' (the recording's /tf, into `base_frame`) or a robot.yaml path."""
    return TfPoses(source, base_frame=base_frame) if poses == "tf" else RobotPoses(poses, source=source)


__all__ = ["RobotPoses", "TfPoses", "camera_poses"]
