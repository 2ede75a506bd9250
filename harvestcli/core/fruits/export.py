"""Viewing the fitted fruits: binary PLY clouds (NumPy) and Foxglove `SceneUpdate` messages in an MCAP log.

PLY: one file per frame, `binary_little_endian` vertices `x y z` (float32) and `red green blue` (uint8): each
fruit's points in a colour of its own, and its fitted sphere as a Fibonacci-sampled shell in a lighter shade of the
same colour (rejected fruits: their points in grey, no sphere). Readable by Open3D, MeshLab, CloudCompare.

MCAP: topic `/fruits` (`foxglove.SceneUpdate`, JSON encoding, the JSON Schema below): per frame one entity per
fitted fruit holding a translucent sphere (diameter 2r, at the centre) and an arrow along the approach axis that
ends at the centre (the gripper's path), in the camera's optical frame.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from harvestcli.core.atomic import write_bytes
from harvestcli.core.fruits.model import FruitResult
from harvestcli.core.geometry.transforms import quat_xyzw_from_matrix, rot_y

PALETTE = np.array([
    [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180], [70, 240, 240],
    [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [220, 190, 255], [170, 110, 40], [128, 0, 0],
], dtype=np.uint8)
GREY = np.array([128, 128, 128], dtype=np.uint8)
SCENE_TOPIC = "/fruits"
ARROW_LENGTH_M = 0.12


def sphere_samples(center: np.ndarray, radius: float, n: int = 400) -> np.ndarray:
    """(n, 3) points evenly spread over a sphere (Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    rho = np.sqrt(1.0 - z * z)
    ang = np.pi * (1.0 + 5.0**0.5) * i
    return center + radius * np.stack([rho * np.cos(ang), rho * np.sin(ang), z], axis=1)


def ply_bytes(points: np.ndarray, colors: np.ndarray) -> bytes:
    """(N, 3) points and (N, 3) uint8 colours → a binary little-endian PLY file."""
    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, name in enumerate("xyz"):
        vertex[name] = points[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vertex[name] = colors[:, k]
    header = ("ply\nformat binary_little_endian 1.0\ncomment harvestcli model-fruits: fruit points and fitted spheres\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    return header.encode("ascii") + vertex.tobytes()


def frame_cloud(fruits: Sequence[FruitResult]) -> tuple[np.ndarray, np.ndarray]:
    pts, cols = [np.zeros((0, 3))], [np.zeros((0, 3), dtype=np.uint8)]
    for f in fruits:
        colour = PALETTE[(f.id - 1) % len(PALETTE)] if f.status == "ok" else GREY
        pts.append(f.points)
        cols.append(np.tile(colour, (len(f.points), 1)))
        if f.status == "ok":
            shell = sphere_samples(f.center, f.radius)
            pts.append(shell)
            light = (colour.astype(np.int32) + 255) // 2
            cols.append(np.tile(light.astype(np.uint8), (len(shell), 1)))
    return np.concatenate(pts), np.concatenate(cols)


def write_frame_ply(path: str | os.PathLike[str], fruits: Sequence[FruitResult]) -> None:
    pts, cols = frame_cloud(fruits)
    write_bytes(path, ply_bytes(pts, cols))


def _vec(x: float, y: float, z: float) -> dict[str, float]:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _pose(position: np.ndarray, R: np.ndarray) -> dict[str, Any]:
    qx, qy, qz, qw = (float(v) for v in quat_xyzw_from_matrix(R))
    return {"position": _vec(*position), "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}


def scene_update(fruits: Sequence[FruitResult], *, stamp_ns: int, frame_id: str, key: str) -> dict[str, Any]:
    """A foxglove.SceneUpdate (JSON form) with a sphere and an approach arrow per fitted fruit."""
    stamp = {"sec": int(stamp_ns // 1_000_000_000), "nsec": int(stamp_ns % 1_000_000_000)}
    entities = []
    for f in fruits:
        if f.status != "ok":
            continue
        r, g, b = (int(v) / 255.0 for v in PALETTE[(f.id - 1) % len(PALETTE)])
        R = f.T_camera_fruit[:3, :3]
        axis = R[:, 2]
        R_arrow = R @ rot_y(-np.pi / 2)  # the arrow points along its pose's +x: map x onto the axis
        start = f.center - ARROW_LENGTH_M * axis
        entities.append({
            "timestamp": stamp, "frame_id": frame_id, "id": f"fruit-{f.id}", "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": False,
            "metadata": [{"key": "key", "value": key}, {"key": "annotation_id", "value": str(f.annotation_id)},
                         {"key": "radius_m", "value": f"{f.radius:.4f}"}],
            "arrows": [{"pose": _pose(start, R_arrow), "shaft_length": ARROW_LENGTH_M * 0.8, "shaft_diameter": 0.004,
                        "head_length": ARROW_LENGTH_M * 0.2, "head_diameter": 0.012,
                        "color": {"r": r, "g": g, "b": b, "a": 1.0}}],
            "spheres": [{"pose": _pose(f.center, np.eye(3)), "size": _vec(2 * f.radius, 2 * f.radius, 2 * f.radius),
                         "color": {"r": r, "g": g, "b": b, "a": 0.5}}],
        })
    return {"deletions": [{"timestamp": stamp, "type": 1, "id": ""}], "entities": entities}


def _schema() -> dict[str, Any]:
    num = {"type": "number"}
    time = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                             "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
    vec3 = {"type": "object", "title": "foxglove.Vector3", "properties": {"x": num, "y": num, "z": num}}
    quat = {"type": "object", "title": "foxglove.Quaternion", "properties": {"x": num, "y": num, "z": num, "w": num}}
    pose = {"type": "object", "title": "foxglove.Pose", "properties": {"position": vec3, "orientation": quat}}
    color = {"type": "object", "title": "foxglove.Color", "properties": {"r": num, "g": num, "b": num, "a": num}}
    arrow = {"type": "object", "title": "foxglove.ArrowPrimitive", "properties": {
        "pose": pose, "shaft_length": num, "shaft_diameter": num, "head_length": num, "head_diameter": num,
        "color": color}}
    sphere = {"type": "object", "title": "foxglove.SpherePrimitive",
              "properties": {"pose": pose, "size": vec3, "color": color}}
    kv = {"type": "object", "title": "foxglove.KeyValuePair",
          "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}
    deletion = {"type": "object", "title": "foxglove.SceneEntityDeletion", "properties": {
        "timestamp": time, "type": {"type": "integer", "title": "foxglove.SceneEntityDeletionType",
                                    "description": "0 MATCHING_ID, 1 ALL", "oneOf": [{"const": 0}, {"const": 1}]},
        "id": {"type": "string"}}}
    entity = {"type": "object", "title": "foxglove.SceneEntity", "properties": {
        "timestamp": time, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": time,
        "frame_locked": {"type": "boolean"}, "metadata": {"type": "array", "items": kv},
        "arrows": {"type": "array", "items": arrow}, "spheres": {"type": "array", "items": sphere}}}
    return {"title": "foxglove.SceneUpdate", "description": "An update to the entities displayed in a 3D scene",
            "type": "object", "properties": {"deletions": {"type": "array", "items": deletion},
                                             "entities": {"type": "array", "items": entity}}}


class SceneWriter:
    """Writes one `foxglove.SceneUpdate` per frame to a plain MCAP file, atomically (renamed on `close()`), through
    `core.io.foxglove.FoxgloveMcapWriter` with this module's schema."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from harvestcli.core.io.writers.foxglove import FoxgloveMcapWriter

        self._log = FoxgloveMcapWriter(path, library="harvestcli model-fruits")
        self._log.channel(SCENE_TOPIC, "foxglove.SceneUpdate", schema=_schema())  # the channel even with no frames

    def write(self, fruits: Sequence[FruitResult], *, stamp_ns: int, frame_id: str, key: str) -> None:
        self._log.write(SCENE_TOPIC, scene_update(fruits, stamp_ns=stamp_ns, frame_id=frame_id, key=key),
                        schema_name="foxglove.SceneUpdate", stamp_ns=stamp_ns)

    def close(self) -> None:
        self._log.close()

    def abort(self) -> None:
        self._log.abort()
