"""`harvest run`'s workspace views: where the fruits, obstacles and approaches of a run are in space.

`workspace_views` draws them at the end of a run, from the final plan: DIR/scene.mcap (the plan as a Foxglove
scene, as `harvest plan --mcap-out` writes it), DIR/workspace/frames/STEM.png for each frame whose overlay the
report shows (top and side view in that frame's camera frame, `core.render.workspace_view`) and
DIR/workspace/fused.png for a fused octree (base frame, every frame). `workspace_scene` turns a run's records
(fruits.json frames, plan.json picks, an octree's boxes and voxels) into the scene those pictures draw.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from harvestcli.core.pipeline.config import OCTREE_DIR, SCENE_NAME, VIEW_DIR
from harvestcli.core.pipeline.report import image_indices

if TYPE_CHECKING:
    from harvestcli.core.octree.workspace import Workspace
    from harvestcli.core.pipeline.stages import RunState
    from harvestcli.core.planning import Obstacles
    from harvestcli.core.render.workspace_view import WorkspaceScene

MAX_VIEW_CAMERAS = 24  # frustums drawn in the fused view (evenly spread over the frames beyond that)


def _xyz(T: Sequence[Sequence[float]]) -> np.ndarray:
    return np.asarray(T, np.float64)[:3, 3]


def _move(T: np.ndarray, p: Sequence[float]) -> np.ndarray:
    return T[:3, :3] @ np.asarray(p, np.float64) + T[:3, 3]


def workspace_scene(*, frame: str, frame_name: str, title: str, T_view_base: np.ndarray,
                    frames: Sequence[tuple[dict[str, Any], np.ndarray]], picks: Sequence[dict[str, Any]],
                    obstacles: Sequence[dict[str, Any]], voxels_m: np.ndarray, voxel_size_m: float,
                    T_view_octree: np.ndarray | None = None) -> WorkspaceScene:
    """The scene of a workspace view (core.render.workspace_view) from a run's records, in the view's frame:
    `frames` = (fruits.json frame record, T_base_camera) for each frame shown (its fruits and camera frustum),
    `picks` plan.json's picks (base frame; those of the frames shown are drawn: planned ones as arrows from
    pre-grasp to grasp, blocked ones in red with the boxes in their `blocked_by`), `obstacles` and `voxels_m` an
    octree's boxes and voxel centres in the octree's frame (`T_view_octree` moves them into the view; default
    identity). Fruit status: rejected (by model-fruits), else its pick's status."""
    from harvestcli.core.render import workspace_view as wv

    T_vb = np.asarray(T_view_base, np.float64)
    T_vo = np.eye(4) if T_view_octree is None else np.asarray(T_view_octree, np.float64)
    keys = {fr["key"] for fr, _ in frames}
    by_fruit = {(p["key"], p["fruit_id"]): p for p in picks if p.get("key") in keys}
    fruits, cameras = [], []
    for fr, T_bc in frames:
        T_vc = T_vb @ np.asarray(T_bc, np.float64)
        if fr.get("intrinsics"):
            cameras.append(wv.Camera(T=T_vc, intrinsics=fr["intrinsics"]))
        for f in fr.get("fruits", []):
            if not f.get("center_m") or f.get("radius_m") is None:
                continue
            p = by_fruit.get((fr["key"], f["id"]), {})
            status = "rejected" if f.get("status") != "ok" else (p.get("status") or "skipped")
            fruits.append(wv.Fruit(center=_move(T_vc, f["center_m"]), radius=float(f["radius_m"]), status=status,
                                   id=f["id"]))
    approaches, blocking = [], set()
    for p in by_fruit.values():
        blocked = p.get("status") != "planned" and bool(p.get("blocked_by"))
        if (p.get("status") == "planned" or blocked) and p.get("T_base_approach") and p.get("T_base_grasp"):
            approaches.append(wv.Approach(start=_move(T_vb, _xyz(p["T_base_approach"])),
                                          end=_move(T_vb, _xyz(p["T_base_grasp"])), blocked=blocked))
        if blocked:
            blocking.update(str(b) for b in p["blocked_by"])
    boxes = [wv.Box.from_min_max(o["min_m"], o["max_m"], T=T_vo, cls=o.get("class", "other"), id=o.get("id"),
                                 blocking=str(o.get("id")) in blocking) for o in obstacles]
    vox = np.asarray(voxels_m, np.float64).reshape(-1, 3)
    if len(vox):
        vox = vox @ T_vo[:3, :3].T + T_vo[:3, 3]
    if len(cameras) > MAX_VIEW_CAMERAS:
        cameras = [cameras[i] for i in sorted(image_indices(len(cameras), MAX_VIEW_CAMERAS))]
    return wv.WorkspaceScene(frame=frame, frame_name=frame_name, title=title, boxes=boxes, voxels=vox,
                             voxel_size=float(voxel_size_m), fruits=fruits, approaches=approaches, cameras=cameras)


def write_workspace_view(path: str | Path, scene: WorkspaceScene) -> None:
    """Draw `scene` (top and side view, legend) and write it as PNG atomically."""
    from harvestcli.core.render.workspace_view import draw_workspace, write_png

    write_png(path, draw_workspace(scene).image)


def workspace_views(st: RunState, records: list[dict[str, Any]], doc: dict[str, Any], *, all_obs: Obstacles,
                    fused: Workspace | None, max_images: int) -> dict[str, Any]:
    """The report's pictures of where things are: DIR/scene.mcap (the plan as a Foxglove scene, as `harvest plan
    --mcap-out` writes it) and, for the frames whose overlay the report shows, DIR/workspace/frames/STEM.png (top and side
    view in the frame's camera frame, with its octree's boxes and voxels, or the fused ones), plus
    DIR/workspace/fused.png for a fused octree (base frame, every frame). Sets each record's `workspace`."""
    from harvestcli.core.planning.scene import write_scene_mcap

    out = st.out
    write_scene_mcap(out / SCENE_NAME, doc, all_obs, stamp_ns=int(records[0]["stamp_ns"]) if records else 0)
    T_bc = {f["key"]: np.asarray(f["T_base_camera"], np.float64) for f in doc["frames"]}
    picks: dict[str, list[dict[str, Any]]] = {}
    for p in doc["picks"]:
        picks.setdefault(p["key"], []).append(p)
    if fused is not None:
        f_obs, f_vox, f_size = fused.obstacles, fused.occupied.centers_m, fused.config.voxel_m
    shown = image_indices(len(records), max_images)
    for i, rec in enumerate(records):
        rec.pop("workspace", None)
        key = rec["key"]
        if i not in shown or key not in T_bc:
            continue
        T_cb = np.linalg.inv(T_bc[key])
        if fused is None:
            oc = json.loads((out / OCTREE_DIR / rec["octree"]["dir"] / "octree.json").read_text(encoding="utf-8"))
            obs, vox, size, T_vo = oc["obstacles"], [v["center_m"] for v in oc["voxels"]], oc["voxel_size_m"], None
        else:
            obs, vox, size, T_vo = f_obs, f_vox, f_size, T_cb
        scene = workspace_scene(frame="camera", frame_name=rec["fruits"].get("frame_id") or "", title=f"{key}: camera frame",
                                T_view_base=T_cb, frames=[(rec["fruits"], T_bc[key])], picks=picks.get(key, []),
                                obstacles=obs, voxels_m=np.asarray(vox, np.float64), voxel_size_m=size, T_view_octree=T_vo)
        rel = f"{VIEW_DIR}/frames/{Path(rec['overlay']).stem}.png"
        write_workspace_view(out / rel, scene)
        rec["workspace"] = rel
    views: dict[str, Any] = {"mcap": str((out / SCENE_NAME).resolve()), "fused": None}
    if fused is not None:
        scene = workspace_scene(frame="base", frame_name=st.robot.base_frame, title="fused octree: base frame",
                                T_view_base=np.eye(4), frames=[(r["fruits"], T_bc[r["key"]]) for r in records
                                                               if r["key"] in T_bc],
                                picks=doc["picks"], obstacles=f_obs, voxels_m=f_vox, voxel_size_m=f_size)
        views["fused"] = f"{VIEW_DIR}/fused.png"
        write_workspace_view(out / views["fused"], scene)
    return views


__all__ = ["workspace_scene", "workspace_views", "write_workspace_view"]
