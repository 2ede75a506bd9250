"""build-octree and plan share one robot/TF model: the same stamped frame gets the same camera pose in both."""

from __future__ import annotations

import json

import numpy as np
import yaml

from harvestcli.core.geometry.transforms import rot_x, rot_z, transform_from
from harvestcli.core.records import Frame

T0_NS, T1_NS = 1_000_000_000, 1_200_000_000
STAMP_NS = 1_050_000_000  # between the two /tf samples: a quarter of the way


def _recording(tmp_path):
    from harvestcli.core.io.writers.recording import StampedTransform, write_recording

    moves = {T0_NS: transform_from(rot_z(0.0), [0.0, 0.0, 0.5]), T1_NS: transform_from(rot_z(0.4), [0.2, 0.0, 0.5])}
    frames = [Frame(key=str(i), stamp_ns=s, color=np.full((8, 8, 3), 40, np.uint8)) for i, s in enumerate(moves)]
    path = tmp_path / "rec.mcap"
    write_recording(path, frames, format="mcap", depth_encoding=None,
                    transforms=lambda fr: [StampedTransform(parent_frame_id="base", child_frame_id="tool0",
                                                            T_parent_child=moves[fr.stamp_ns])],
                    static_transforms=[
                        StampedTransform(parent_frame_id="tool0", child_frame_id="gripper",
                                         T_parent_child=transform_from(np.eye(3), [0.0, 0.0, 0.15]), stamp_ns=0),
                        StampedTransform(parent_frame_id="gripper", child_frame_id="camera",
                                         T_parent_child=transform_from(rot_x(0.3), [0.0, -0.07, -0.06]), stamp_ns=0)])
    return path, moves


def test_build_octree_and_plan_place_a_stamped_frame_identically(tmp_path):
    from harvestcli.core.io.sources import open_source
    from harvestcli.core.octree.workspace.poses import camera_poses
    from harvestcli.core.planning import plan_files

    rec, moves = _recording(tmp_path)
    robot = tmp_path / "robot.yaml"
    robot.write_text(yaml.safe_dump({"arm": "none", "base_frame": "base", "ee_frame": "tool0",
                                     "gripper_frame": "gripper", "camera_frame": "camera", "tf_topic": "/tf"}))
    fruits = tmp_path / "fruits.json"
    fruits.write_text(json.dumps({"frames": [{"key": "mid", "stamp_ns": STAMP_NS, "frame_id": "camera", "fruits": [
        {"id": 1, "status": "ok", "center_m": [0.0, 0.0, 0.5], "radius_m": 0.04, "theta_rad": 0.0,
         "phi_rad": 0.0}]}]}))

    plan = plan_files(fruits=fruits, robot=robot, recording=rec).doc
    T_plan = np.array(plan["frames"][0]["T_base_camera"])  # rounded to 9 decimals in plan.json
    src = open_source(rec)
    T_tf = camera_poses("tf", source=src, base_frame="base").T_ref_camera("mid", STAMP_NS, camera_frame="camera")
    T_yaml = camera_poses(str(robot), source=src).T_ref_camera("mid", STAMP_NS, camera_frame="camera")

    T_ee = transform_from(rot_z(0.1), [0.05, 0.0, 0.5])  # slerp and lerp a quarter of the way
    expected = T_ee @ transform_from(np.eye(3), [0.0, 0.0, 0.15]) @ transform_from(rot_x(0.3), [0.0, -0.07, -0.06])
    assert np.allclose(T_tf, expected, atol=1e-12)
    assert np.allclose(T_yaml, T_tf, atol=1e-12)
    assert np.allclose(T_plan, T_tf, atol=1e-9)
    # the stamp is not on a sample: the nearest sample would place the camera elsewhere
    assert not np.allclose(moves[T0_NS] @ np.linalg.inv(T_ee) @ expected, expected, atol=1e-3)
