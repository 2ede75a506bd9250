"""Reading plan inputs: fruits.json frames, octree.json obstacles, and each frame's flange pose.

Obstacles to the base frame: octree.json's boxes are in its `frame_id`. When that is the base frame they are
used as they are; otherwise they are in the camera frame of one frame, found by the file's `key` or its one-entry
`frames` list (as build-octree writes for a single frame; a frame key of fruits.json / robot.yaml), else by its `stamp_ns` on the tf topic, else — when fruits.json holds one
frame, or all its frames share one camera pose — that frame. The 8 corners of each box are mapped with
T_base_camera and their axis-aligned bounding box is taken (see `collision.transform_boxes`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.errors import GeometryError, InputError
from harvestcli.core.geometry.transforms import rotation_from_angles, transform_from_any
from harvestcli.core.planning.collision import Obstacles, transform_boxes
from harvestcli.core.planning.planner import FruitTarget, camera_pose
from harvestcli.core.planning.robot import RobotConfig
from harvestcli.core.records import MAX_MAGNITUDE, sane_number


@dataclass(frozen=True, kw_only=True)
class FruitFrame:
    key: str
    stamp_ns: int
    frame_id: str
    targets: list[FruitTarget]


@dataclass(frozen=True, kw_only=True)
class ObstacleFile:
    path: Path | None
    frame_id: str
    key: str | None
    stamp_ns: int | None
    obstacles: Obstacles


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, f"cannot read: {err}") from None
    except json.JSONDecodeError as err:
        raise InputError(path, f"not valid JSON: {err}") from None


def _finite(value: Any, n: int | None = None) -> np.ndarray | None:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if not np.all(np.isfinite(arr)) or (n is not None and arr.shape != (n,)) or np.any(np.abs(arr) > MAX_MAGNITUDE):
        return None
    return arr


def fruits_from_doc(doc: Any, *, path: Path | None = None) -> list[FruitFrame]:
    """fruits.json (SPEC §2) → frames of FruitTargets; InputError naming the entry for anything malformed."""
    if not isinstance(doc, dict) or not isinstance(doc.get("frames"), list):
        raise InputError(path, 'not a fruits.json: expected {"frames": [{"key", "stamp_ns", "fruits": [...]}]}')
    frames = []
    for i, fr in enumerate(doc["frames"]):
        where = f"frames[{i}]"
        if not isinstance(fr, dict) or not isinstance(fr.get("key"), str):
            raise InputError(path, f"{where}: needs a string key")
        stamp = fr.get("stamp_ns", 0)
        if isinstance(stamp, bool) or not isinstance(stamp, int):
            raise InputError(path, f"{where} ({fr['key']}): stamp_ns must be an integer, got {stamp!r}")
        fruits = fr.get("fruits", [])
        if not isinstance(fruits, list):
            raise InputError(path, f"{where} ({fr['key']}): fruits must be a list")
        targets = []
        for j, f in enumerate(fruits):
            fw = f"{where}.fruits[{j}]"
            if not isinstance(f, dict):
                raise InputError(path, f"{fw}: must be an object")
            status = f.get("status", "ok")
            if status not in ("ok", "rejected"):
                raise InputError(path, f"{fw}: status must be ok or rejected, got {status!r}")
            radius = f.get("radius_m")
            if not sane_number(radius) or (radius <= 0 and status == "ok"):
                if status == "ok":
                    raise InputError(path, f"{fw}: radius_m must be a positive number up to {MAX_MAGNITUDE:g}, "
                                           f"got {radius!r}")
                radius = 0.0
            T = None
            centre = _finite(f.get("center_m"), 3)
            if f.get("T_camera_fruit") is not None:
                try:
                    T = transform_from_any(f["T_camera_fruit"], name="T_camera_fruit")
                except GeometryError as err:
                    raise InputError(path, f"{fw}: {err}") from None
                if centre is None:
                    centre = T[:3, 3].copy()
            else:
                theta, phi = f.get("theta_rad", 0.0), f.get("phi_rad", 0.0)
                if centre is None or _finite([theta, phi], 2) is None:
                    if status == "ok":
                        raise InputError(path, f"{fw}: needs T_camera_fruit, or center_m [x, y, z] with theta_rad "
                                               f"and phi_rad (finite numbers within ±{MAX_MAGNITUDE:g})")
                    centre, theta, phi = np.zeros(3), 0.0, 0.0
                T = np.eye(4)
                T[:3, :3] = rotation_from_angles(float(theta), float(phi))
                T[:3, 3] = centre
            targets.append(FruitTarget(key=fr["key"], stamp_ns=int(stamp), fruit_id=f.get("id", j + 1),
                                       annotation_id=f.get("annotation_id"), status=status,
                                       reason=str(f.get("reason", "") or ""), T_camera_fruit=T,
                                       radius_m=float(radius), center_m=centre))
        frames.append(FruitFrame(key=fr["key"], stamp_ns=int(stamp), frame_id=str(fr.get("frame_id", "") or ""),
                                 targets=targets))
    return frames


def load_fruits(path: str | os.PathLike[str]) -> list[FruitFrame]:
    p = Path(path)
    return fruits_from_doc(_read_json(p), path=p)


def obstacles_from_doc(doc: Any, *, path: Path | None = None) -> ObstacleFile:
    """octree.json (SPEC §2) → its obstacle boxes (still in its frame_id)."""
    # "obstacles" must be there (build-octree writes it even when empty): a fruits.json or predictions.json given
    # by mistake must not plan as a free workspace
    if not isinstance(doc, dict) or not isinstance(doc.get("obstacles"), list):
        what = "no 'obstacles' list" if isinstance(doc, dict) else f"a JSON {type(doc).__name__}"
        raise InputError(path, f'not an octree.json ({what}): expected {{"frame_id", "obstacles": [{{"id", "class", '
                               '"min_m", "max_m"}]}')
    ids, classes, lo, hi = [], [], [], []
    for i, ob in enumerate(doc.get("obstacles", [])):
        where = f"obstacles[{i}]"
        if not isinstance(ob, dict):
            raise InputError(path, f"{where}: must be an object")
        a, b = _finite(ob.get("min_m"), 3), _finite(ob.get("max_m"), 3)
        if a is None or b is None:
            raise InputError(path, f"{where}: min_m and max_m must be 3 finite numbers within ±{MAX_MAGNITUDE:g} m "
                                   "each")
        if np.any(a > b):
            raise InputError(path, f"{where}: min_m {a.tolist()} exceeds max_m {b.tolist()}")
        ids.append(ob.get("id", i))
        classes.append(str(ob.get("class", "other")))
        lo.append(a)
        hi.append(b)
    key = doc.get("key")
    listed = doc.get("frames")
    if key is None and isinstance(listed, list) and len(listed) == 1 and isinstance(listed[0], str):
        key = listed[0]  # build-octree of one frame lists its key
    stamp = doc.get("stamp_ns")
    return ObstacleFile(path=path, frame_id=str(doc.get("frame_id", "") or ""),
                        key=key if isinstance(key, str) else None,
                        stamp_ns=stamp if isinstance(stamp, int) and not isinstance(stamp, bool) else None,
                        obstacles=Obstacles(tuple(ids), tuple(classes), np.array(lo).reshape(-1, 3),
                                            np.array(hi).reshape(-1, 3)))


def load_obstacles(path: str | os.PathLike[str]) -> ObstacleFile:
    p = Path(path)
    return obstacles_from_doc(_read_json(p), path=p)


class PoseSource:
    """T_base_ee per frame: robot.yaml's frames / T_base_ee, or the tf topic of the recording."""

    def __init__(self, robot: RobotConfig, *, recording: Path | None = None) -> None:
        self.robot = robot
        self.tf = None
        self.fallback_keys: list[str] = []  # frames posed by the top-level T_base_ee though `frames:` lists others
        rec = recording or robot.recording
        if robot.tf_topic is not None:
            if rec is None:
                raise InputError(robot.path, "key tf_topic: the recording to read it from is unknown; give "
                                             "recording: PATH in robot.yaml or --recording")
            from harvestcli.core.io.recording.tf import read_tf

            self.tf = read_tf(rec, tf_topic=robot.tf_topic)
        elif recording is not None:
            raise InputError(robot.path, "--recording given but robot.yaml has no tf_topic to read from it")

    def fixed_transforms(self, stamp_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(T_ee_gripper, T_gripper_camera): robot.yaml's, or looked up on the tf topic."""
        r = self.robot
        T_eg, T_gc = r.T_ee_gripper, r.T_gripper_camera
        if (T_eg is None or T_gc is None) and self.tf is not None:
            cam = r.camera_frame
            if T_eg is None:
                T_eg = self._lookup(r.ee_frame, r.gripper_frame, stamp_ns, "T_ee_gripper")
            if T_gc is None:
                if cam is None:
                    raise InputError(r.path, "key camera_frame: needed to read T_gripper_camera from the tf topic")
                T_gc = self._lookup(r.gripper_frame, cam, stamp_ns, "T_gripper_camera")
        return T_eg, T_gc  # type: ignore[return-value]

    def _lookup(self, target: str, source: str, stamp_ns: int, what: str) -> np.ndarray:
        try:
            return self.tf.lookup(target, source, stamp_ns)  # type: ignore[union-attr]
        except GeometryError as err:
            raise InputError(self.tf.source if self.tf is not None else None,  # type: ignore[union-attr]
                             f"{what} at stamp {stamp_ns}: {err}") from None

    def T_base_ee(self, key: str, stamp_ns: int) -> np.ndarray:
        r = self.robot
        if self.tf is not None:
            return self._lookup(r.base_frame, r.ee_frame, stamp_ns, f"T_base_ee of frame {key}")
        if key in r.frame_poses:
            return r.frame_poses[key]
        # a folder source's key ('000001.png') against robot.yaml's ('color/000001.png'), or the other way round
        hits = [k for k in r.frame_poses if k.endswith("/" + key) or key.endswith("/" + k)]
        if len(hits) == 1:
            return r.frame_poses[hits[0]]
        if r.T_base_ee is not None:
            if r.frame_poses and key not in self.fallback_keys:
                self.fallback_keys.append(key)
            return r.T_base_ee
        listed = ", ".join(list(r.frame_poses)[:5]) + (" ..." if len(r.frame_poses) > 5 else "")
        raise InputError(r.path, f"key frames: no T_base_ee for frame {key!r} (listed: {listed}) and no "
                                 "top-level T_base_ee to fall back on")


def obstacles_in_base(ob: ObstacleFile, *, robot: RobotConfig, poses: PoseSource,
                      frames: list[FruitFrame]) -> tuple[Obstacles, str]:
    """The boxes in the base frame, and how their frame was found (for the summary)."""
    if len(ob.obstacles) == 0:
        return ob.obstacles, "none"
    if ob.frame_id and ob.frame_id.lstrip("/") == robot.base_frame.lstrip("/"):
        return ob.obstacles, f"{robot.base_frame} (as given)"
    if ob.frame_id and poses.tf is not None and ob.stamp_ns is not None:
        try:
            T = poses.tf.lookup(robot.base_frame, ob.frame_id, ob.stamp_ns)
        except GeometryError as err:
            raise InputError(ob.path, f"frame_id {ob.frame_id} at stamp_ns {ob.stamp_ns}: {err}") from None
        return transform_boxes(ob.obstacles, T), f"{ob.frame_id} at {ob.stamp_ns} (tf)"
    frame: FruitFrame | None = None
    if ob.key is not None:
        frame = next((f for f in frames if f.key == ob.key), None)
        if frame is None:
            stamp = ob.stamp_ns if ob.stamp_ns is not None else 0
            T_eg, T_gc = poses.fixed_transforms(stamp)
            T = poses.T_base_ee(ob.key, stamp) @ T_eg @ T_gc
            return transform_boxes(ob.obstacles, T), f"camera of frame {ob.key}"
    elif len(frames) == 1:
        frame = frames[0]
    else:
        cams = []
        for f in frames:
            T_eg, T_gc = poses.fixed_transforms(f.stamp_ns)
            cams.append(poses.T_base_ee(f.key, f.stamp_ns) @ T_eg @ T_gc)
        if cams and all(np.allclose(c, cams[0], atol=1e-9) for c in cams):
            frame = frames[0]
        else:
            raise InputError(ob.path, f"the obstacles are in frame {ob.frame_id or '(no frame_id)'}, not "
                                      f"{robot.base_frame}, and the file names no frame key; the fruits file holds "
                                      f"{len(frames)} frames with different camera poses, so which camera they were "
                                      "seen from is unknown (add \"key\": FRAME_KEY to octree.json)")
    T_eg, T_gc = poses.fixed_transforms(frame.stamp_ns)
    T = poses.T_base_ee(frame.key, frame.stamp_ns) @ T_eg @ T_gc
    return transform_boxes(ob.obstacles, T), f"camera of frame {frame.key}"


__all__ = ["FruitFrame", "ObstacleFile", "PoseSource", "fruits_from_doc", "load_fruits", "load_obstacles",
           "obstacles_from_doc", "obstacles_in_base", "camera_pose"]
