"""build-octree's files: octree.json (SPEC §2), octree.ply / cloud.ply, octree.bt and a Foxglove SceneUpdate MCAP."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from harvestcli.core.octree import tree as ot
from harvestcli.core.octree.workspace.builder import Workspace
from harvestcli.core.octree.workspace.points import FRUIT

CLASS_COLORS = np.array([[140, 90, 40], [60, 170, 60], [150, 150, 150], [220, 30, 30]], np.uint8)


def octree_json(ws: Workspace) -> dict[str, Any]:
    """octree.json (SPEC §2) plus what the run used: mode, frames, counts, root cube, fruit spheres."""
    occ = ws.occupied
    centers = occ.centers_m
    voxels = [{"center_m": [round(float(v), 6) for v in centers[i]], "size_m": ws.config.voxel_m,
               "count": int(occ.counts[i]), "class": ot.CLASS_NAMES[int(occ.class_ids[i])]} for i in range(len(occ))]
    root = None
    if len(ws.octree):
        depth, lo, size = ws.octree.root_node()
        root = {"depth": depth, "min_m": [round(float(v), 6) for v in lo], "size_m": size}
    return {
        "frame_id": ws.frame_id, "voxel_size_m": ws.config.voxel_m, "min_points": ws.config.min_points,
        "clearance_m": ws.config.clearance_m, "mode": ws.config.mode, "frames": ws.frames,
        "n_occupied": len(occ), "n_free": int(len(ws.octree) - len(occ)), "n_removed_by_clearance": ws.removed,
        "root": root,
        "fruits": [{"id": f.id, "key": f.key, "center_m": [round(float(v), 6) for v in f.center_m],
                    "radius_m": round(float(f.radius_m), 6), "source": f.source} for f in ws.fruits],
        "voxels": voxels, "obstacles": ws.obstacles,
    }


def ply_bytes(points_m: np.ndarray, colors: np.ndarray, *, comment: str = "harvestcli") -> bytes:
    """Binary little-endian PLY of (N, 3) float32 vertices with uchar red/green/blue."""
    pts = np.asarray(points_m, dtype="<f4").reshape(-1, 3)
    col = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
    rec = np.empty(len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec["r"], rec["g"], rec["b"] = col[:, 0], col[:, 1], col[:, 2]
    header = (f"ply\nformat binary_little_endian 1.0\ncomment {comment}\nelement vertex {len(pts)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    return header.encode("ascii") + rec.tobytes()


def fruit_palette(ids: np.ndarray) -> np.ndarray:
    """Distinct colours per fruit id (golden-ratio hues, saturated, never green or brown-dark)."""
    ids = np.asarray(ids, dtype=np.int64)
    h = (ids * 0.618033988749895) % 1.0
    # HSV (h, 0.85, 1.0) → RGB
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    v, s = 1.0, 0.85
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack([np.stack([np.full_like(f, v), t, np.full_like(f, p)], 1),
                      np.stack([q, np.full_like(f, v), np.full_like(f, p)], 1),
                      np.stack([np.full_like(f, p), np.full_like(f, v), t], 1),
                      np.stack([np.full_like(f, p), q, np.full_like(f, v)], 1),
                      np.stack([t, np.full_like(f, p), np.full_like(f, v)], 1),
                      np.stack([np.full_like(f, v), np.full_like(f, p), q], 1)], 0)
    rgb = table[i, np.arange(len(ids))]
    return (rgb * 255).round().astype(np.uint8)


def cloud_colors(classes: np.ndarray, fruit_ids: np.ndarray) -> np.ndarray:
    col = CLASS_COLORS[np.minimum(classes, FRUIT)].copy()
    fruit = classes == FRUIT
    if fruit.any():
        col[fruit] = fruit_palette(fruit_ids[fruit])
    return col


def write_outputs(ws: Workspace, out: Path, *, mcap_out: Path | None = None, stamp_ns: int = 0) -> dict[str, str]:
    """octree.json, octree.ply, cloud.ply, octree.bt in `out` (atomic); `mcap_out` a Foxglove SceneUpdate log."""
    from harvestcli.core.atomic import write_bytes, write_json

    out.mkdir(parents=True, exist_ok=True)
    files = {}
    write_json(out / "octree.json", octree_json(ws))
    files["octree.json"] = str(out / "octree.json")
    occ = ws.occupied
    write_bytes(out / "octree.ply", ply_bytes(occ.centers_m, CLASS_COLORS[occ.class_ids], comment="voxel centres"))
    files["octree.ply"] = str(out / "octree.ply")
    write_bytes(out / "cloud.ply", ply_bytes(ws.cloud_m, cloud_colors(ws.cloud_classes, ws.cloud_fruit_ids),
                                             comment="semantic point cloud"))
    files["cloud.ply"] = str(out / "cloud.ply")
    write_bytes(out / "octree.bt", ws.octree.to_bt())
    files["octree.bt"] = str(out / "octree.bt")
    if mcap_out is not None:
        write_scene_mcap(mcap_out, [(stamp_ns, ws)])
        files["mcap"] = str(mcap_out)
    return files


SCENE_UPDATE_SCHEMA: dict[str, Any] = {
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {
            "type": "object", "title": "foxglove.SceneEntity",
            "properties": {
                "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
                "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
                "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object"}},
                "cubes": {"type": "array", "items": {"type": "object", "title": "foxglove.CubePrimitive"}},
                "spheres": {"type": "array", "items": {"type": "object", "title": "foxglove.SpherePrimitive"}},
            }}},
    },
}


def _pose(center: Iterable[float]) -> dict[str, Any]:
    x, y, z = (float(v) for v in center)
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _rgba(rgb: np.ndarray, a: float) -> dict[str, float]:
    return {"r": float(rgb[0]) / 255, "g": float(rgb[1]) / 255, "b": float(rgb[2]) / 255, "a": a}


def scene_update(ws: Workspace, *, stamp_ns: int) -> dict[str, Any]:
    """A foxglove.SceneUpdate: one entity of obstacle boxes (per class colour), one of voxels, one of fruits."""
    ts = {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}
    names = list(ot.CLASS_NAMES)
    boxes = []
    for b in ws.obstacles:
        lo, hi = np.array(b["min_m"]), np.array(b["max_m"])
        boxes.append({"pose": _pose((lo + hi) / 2), "size": dict(zip("xyz", (float(v) for v in hi - lo))),
                      "color": _rgba(CLASS_COLORS[names.index(b["class"])], 0.6)})
    occ = ws.occupied
    voxels = [{"pose": _pose(c), "size": {"x": ws.config.voxel_m, "y": ws.config.voxel_m, "z": ws.config.voxel_m},
               "color": _rgba(CLASS_COLORS[int(k)], 0.35)} for c, k in zip(occ.centers_m, occ.class_ids)]
    spheres = [{"pose": _pose(f.center_m), "size": dict(zip("xyz", [2 * f.radius_m] * 3)),
                "color": _rgba(fruit_palette(np.array([f.id]))[0], 0.9)} for f in ws.fruits]
    base = {"timestamp": ts, "frame_id": ws.frame_id, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
            "metadata": []}
    return {"deletions": [], "entities": [
        {**base, "id": "obstacles", "cubes": boxes, "spheres": []},
        {**base, "id": "voxels", "cubes": voxels, "spheres": []},
        {**base, "id": "fruits", "cubes": [], "spheres": spheres},
    ]}


def write_scene_mcap(path: Path, items: list[tuple[int, Workspace]], *, topic: str = "/harvest/octree") -> None:
    """Foxglove SceneUpdate messages (JSON encoding) in a plain MCAP file, written atomically (through
    `core.io.foxglove.FoxgloveMcapWriter`, with SCENE_UPDATE_SCHEMA)."""
    from harvestcli.core.io.writers.foxglove import FoxgloveMcapWriter

    with FoxgloveMcapWriter(path) as log:
        log.channel(topic, "foxglove.SceneUpdate", schema=SCENE_UPDATE_SCHEMA)
        for stamp_ns, ws in items:
            log.write(topic, scene_update(ws, stamp_ns=stamp_ns), schema_name="foxglove.SceneUpdate", stamp_ns=stamp_ns)


__all__ = ["CLASS_COLORS", "SCENE_UPDATE_SCHEMA", "cloud_colors", "fruit_palette", "octree_json", "ply_bytes",
           "scene_update", "write_outputs", "write_scene_mcap"]
