"""The plan as a Foxglove 3D scene: one `foxglove.SceneUpdate` (JSON encoding) in an MCAP file.

Entities, all in the base frame, on topic /plan/scene: `obstacles` (cubes, brown for branches, green for
leaves, grey otherwise), `fruits` (spheres of the fruit radius: red planned, orange skipped, grey rejected),
`approaches` (an arrow from each pre-grasp to its grasp point; for a fruit whose own approach was replaced by
one from the cone, a thin grey arrow shows its own axis), `observe_poses` (camera axes at each planned
observation pose: x red, y green, z blue), `order` (the pick number above each planned fruit) and `path` (a
line through the planned grasps in pick order). The schema is Foxglove's SceneUpdate JSON Schema (the fields
used here); Foxglove picks its renderer by the schema name.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from harvestcli.core.geometry.transforms import quat_xyzw_from_matrix, transform_from
from harvestcli.core.planning.collision import Obstacles

TOPIC = "/plan/scene"


def _num(description: str = "") -> dict[str, Any]:
    return {"type": "number", **({"description": description} if description else {})}


def _obj(title: str, props: dict[str, Any], description: str = "") -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props, "required": list(props),
            **({"description": description} if description else {})}


def scene_update_schema() -> dict[str, Any]:
    """JSON Schema of foxglove.SceneUpdate with the primitives written here (arrows, cubes, spheres, lines, texts)."""
    vec3 = _obj("foxglove.Vector3", {"x": _num(), "y": _num(), "z": _num()})
    quat = _obj("foxglove.Quaternion", {"x": _num(), "y": _num(), "z": _num(), "w": _num()})
    pose = _obj("foxglove.Pose", {"position": vec3, "orientation": quat})
    color = _obj("foxglove.Color", {"r": _num(), "g": _num(), "b": _num(), "a": _num()})
    time = {"type": "object", "title": "time", "properties": {
        "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
    duration = {"type": "object", "title": "duration", "properties": {
        "sec": {"type": "integer"}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
    arrow = _obj("foxglove.ArrowPrimitive", {"pose": pose, "shaft_length": _num(), "shaft_diameter": _num(),
                                              "head_length": _num(), "head_diameter": _num(), "color": color})
    cube = _obj("foxglove.CubePrimitive", {"pose": pose, "size": vec3, "color": color})
    sphere = _obj("foxglove.SpherePrimitive", {"pose": pose, "size": vec3, "color": color})
    line = _obj("foxglove.LinePrimitive", {
        "type": {"title": "foxglove.LineType", "oneOf": [{"title": "LINE_STRIP", "const": 0},
                                                         {"title": "LINE_LOOP", "const": 1},
                                                         {"title": "LINE_LIST", "const": 2}]},
        "pose": pose, "thickness": _num(), "scale_invariant": {"type": "boolean"},
        "points": {"type": "array", "items": vec3}, "color": color, "colors": {"type": "array", "items": color},
        "indices": {"type": "array", "items": {"type": "integer", "minimum": 0}}})
    text = _obj("foxglove.TextPrimitive", {"pose": pose, "billboard": {"type": "boolean"}, "font_size": _num(),
                                            "scale_invariant": {"type": "boolean"}, "color": color,
                                            "text": {"type": "string"}})
    kv = _obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})
    arr = lambda item: {"type": "array", "items": item}  # noqa: E731
    entity = {"title": "foxglove.SceneEntity", "type": "object", "properties": {
        "timestamp": time, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": duration,
        "frame_locked": {"type": "boolean"}, "metadata": arr(kv), "arrows": arr(arrow), "cubes": arr(cube),
        "spheres": arr(sphere), "cylinders": arr({"type": "object"}), "lines": arr(line),
        "triangles": arr({"type": "object"}), "texts": arr(text), "models": arr({"type": "object"})}}
    deletion = {"title": "foxglove.SceneEntityDeletion", "type": "object", "properties": {
        "timestamp": time, "type": {"title": "foxglove.SceneEntityDeletionType",
                                    "oneOf": [{"title": "MATCHING_ID", "const": 0}, {"title": "ALL", "const": 1}]},
        "id": {"type": "string"}}}
    return {"title": "foxglove.SceneUpdate", "description": "An update to the entities displayed in a 3D scene",
            "type": "object", "properties": {"deletions": arr(deletion), "entities": arr(entity)}}


def _v(p: Any) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _pose(T: np.ndarray) -> dict[str, Any]:
    x, y, z, w = quat_xyzw_from_matrix(T[:3, :3])
    return {"position": _v(T[:3, 3]), "orientation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _arrow_pose(tail: np.ndarray, direction: np.ndarray) -> dict[str, Any]:
    """Pose whose +x points along direction (Foxglove arrows point along +x)."""
    x = direction / max(np.linalg.norm(direction), 1e-12)
    helper = np.array([0.0, 0.0, 1.0]) if abs(x[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    y = np.cross(helper, x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return _pose(transform_from(np.stack([x, y, z], axis=1), tail))


def _arrow(tail: np.ndarray, head: np.ndarray, color: dict[str, float], *, diameter: float = 0.01) -> dict[str, Any]:
    d = np.asarray(head, dtype=np.float64) - np.asarray(tail, dtype=np.float64)
    length = float(np.linalg.norm(d))
    head_len = min(0.3 * length, 0.03)
    return {"pose": _arrow_pose(np.asarray(tail, dtype=np.float64), d), "shaft_length": max(length - head_len, 0.0),
            "shaft_diameter": diameter, "head_length": head_len, "head_diameter": 2.5 * diameter, "color": color}


CLASS_COLORS = {"branch": _color(0.55, 0.35, 0.17, 0.45), "leaf": _color(0.2, 0.65, 0.2, 0.3)}
STATUS_COLORS = {"planned": _color(0.85, 0.1, 0.1, 0.9), "skipped": _color(1.0, 0.6, 0.1, 0.8)}


def scene_update(doc: dict[str, Any], obstacles: Obstacles, *, stamp_ns: int = 0) -> dict[str, Any]:
    """The SceneUpdate message (a dict) for a plan.json document and its obstacles in the base frame."""
    frame = doc.get("frame_id", "base")
    ts = {"sec": int(stamp_ns // 1_000_000_000), "nsec": int(stamp_ns % 1_000_000_000)}

    def entity(eid: str, **prims: Any) -> dict[str, Any]:
        base = {"timestamp": ts, "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False, "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [],
                "lines": [], "triangles": [], "texts": [], "models": []}
        base.update(prims)
        return base

    cubes = [{"pose": _pose(transform_from(np.eye(3), (lo + hi) / 2)), "size": _v(hi - lo),
              "color": CLASS_COLORS.get(cls, _color(0.5, 0.5, 0.5, 0.35))}
             for lo, hi, cls in zip(obstacles.min_m, obstacles.max_m, obstacles.classes)]
    spheres, arrows, axes, texts, path = [], [], [], [], []
    planned = sorted((p for p in doc["picks"] if p["status"] == "planned"), key=lambda p: p["order"])
    for p in doc["picks"]:
        T = np.array(p["T_base_fruit"])
        colour = STATUS_COLORS.get(p["status"], _color(0.5, 0.5, 0.5, 0.6))
        if p["reason"] == "rejected":
            colour = _color(0.5, 0.5, 0.5, 0.5)
        d = 2 * max(float(p["radius_m"]), 0.01)
        spheres.append({"pose": _pose(T), "size": {"x": d, "y": d, "z": d}, "color": colour})
        if p["T_base_approach"] is not None and p["T_base_grasp"] is not None:
            tail, head = np.array(p["T_base_approach"])[:3, 3], np.array(p["T_base_grasp"])[:3, 3]
            arrows.append(_arrow(tail, head, _color(0.1, 0.4, 1.0) if p["status"] == "planned"
                                 else _color(1.0, 0.6, 0.1, 0.8)))
            if p["approach_source"] == "cone":
                own = T[:3, 2]
                arrows.append(_arrow(T[:3, 3] - own * (np.linalg.norm(head - tail) + 0.02), T[:3, 3],
                                     _color(0.6, 0.6, 0.6, 0.7), diameter=0.004))
    for p in planned:
        O = np.array(p["T_base_observe"])
        for k, c in enumerate((_color(1, 0, 0), _color(0, 1, 0), _color(0, 0, 1))):
            axes.append(_arrow(O[:3, 3], O[:3, 3] + 0.06 * O[:3, k], c, diameter=0.004))
        g = np.array(p["T_base_grasp"])[:3, 3]
        path.append(_v(g))
        texts.append({"pose": _pose(transform_from(np.eye(3), np.array(p["T_base_fruit"])[:3, 3] + [0, 0, 0.06])),
                      "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": _color(1, 1, 1),
                      "text": str(p["order"])})
    entities = [entity("obstacles", cubes=cubes), entity("fruits", spheres=spheres),
                entity("approaches", arrows=arrows), entity("observe_poses", arrows=axes),
                entity("order", texts=texts)]
    if len(path) >= 2:
        entities.append(entity("path", lines=[{
            "type": 0, "pose": _pose(np.eye(4)), "thickness": 3.0, "scale_invariant": True, "points": path,
            "color": _color(1.0, 1.0, 0.2, 0.8), "colors": [], "indices": []}]))
    return {"deletions": [{"timestamp": ts, "type": 1, "id": ""}], "entities": entities}


def write_scene_mcap(path: str | os.PathLike[str], doc: dict[str, Any], obstacles: Obstacles, *,
                     stamp_ns: int = 0) -> None:
    """Write the scene as one foxglove.SceneUpdate message (JSON) on /plan/scene, atomically (through
    `core.io.foxglove.FoxgloveMcapWriter`, with `scene_update_schema()`; NaN/inf refused)."""
    from harvestcli.core.io.writers.foxglove import FoxgloveMcapWriter

    msg = scene_update(doc, obstacles, stamp_ns=stamp_ns)
    with FoxgloveMcapWriter(path, allow_nan=False) as log:
        log.write(TOPIC, msg, schema_name="foxglove.SceneUpdate", stamp_ns=int(stamp_ns), schema=scene_update_schema())


__all__ = ["TOPIC", "scene_update", "scene_update_schema", "write_scene_mcap"]
