"""The build: frames' classified points (posed in a reference frame) → the octree, clearance and obstacle boxes.

Octree (`octree/tree.py`, `sensor.py`, `boxes.py`), per `WorkspaceConfig.mode`:
- count (the thesis): a voxel is occupied when one frame puts at least `min_points` points in it; several
  frames fuse in the reference frame by union (counts summed), so the rule does not depend on how many
  frames saw a voxel;
- logodds (OctoMap): per frame, voxels with at least `min_points` points are hits, the voxels on the rays from
  the camera to every endpoint voxel (all classified points, fruit included) are misses; log-odds clamped.
Then voxels within `clearance_m` of a fruit's surface are removed, and each class's remaining voxels merge
into axis-aligned boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from harvestcli.core.geometry.transforms import apply, check_transform
from harvestcli.core.octree import boxes
from harvestcli.core.octree import tree as ot
from harvestcli.core.octree.keys import centers_from_keys, keys_from_points
from harvestcli.core.octree.sensor import LogOddsMap
from harvestcli.core.octree.workspace.points import FRUIT, FramePoints, FruitSphere, WorkspaceConfig


@dataclass(kw_only=True, eq=False)
class Workspace:
    frame_id: str
    config: WorkspaceConfig
    octree: ot.Octree  # every known leaf (occupied after clearance, plus free leaves in logodds mode)
    removed: int  # occupied voxels removed by the fruit clearance
    obstacles: list[dict]
    fruits: list[FruitSphere]  # in frame_id
    cloud_m: np.ndarray  # (N, 3) float32 in frame_id
    cloud_classes: np.ndarray
    cloud_fruit_ids: np.ndarray
    frames: list[str]
    points_in: int = 0

    @property
    def occupied(self) -> ot.Octree:
        return self.octree.occupied_only()


class WorkspaceBuilder:
    """Feed frames with `add(points, T_ref_camera)`, then `finish()`: streaming, memory = the model + the cloud."""

    def __init__(self, config: WorkspaceConfig, *, frame_id: str, cloud_max_points: int = 3_000_000,
                 cloud_max_per_frame: int | None = None) -> None:
        self.config = config
        self.frame_id = frame_id
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.logodds = LogOddsMap(resolution_m=config.voxel_m) if config.mode == "logodds" else None
        self.fruits: list[FruitSphere] = []
        self.cloud: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.frames: list[str] = []
        self.points_in = 0
        self.cloud_max_points = cloud_max_points
        self.cloud_max_per_frame = cloud_max_per_frame  # long fusions: keep an even subsample of each frame's cloud

    def add(self, fp: FramePoints, *, T_ref_camera: np.ndarray | None = None) -> None:
        c = self.config
        T = np.eye(4) if T_ref_camera is None else check_transform(T_ref_camera, name=f"pose of {fp.key}")
        pts = fp.points_m if T_ref_camera is None else apply(T, fp.points_m).astype(np.float32)
        solid = fp.classes != FRUIT
        keys, counts = ot.voxelize(pts[solid], resolution_m=c.voxel_m, classes=fp.classes[solid])
        occ = counts.sum(axis=1) >= c.min_points
        self.points_in += int(solid.sum())
        if self.logodds is not None:
            end_keys = np.unique(keys_from_points(pts, resolution_m=c.voxel_m), axis=0)
            ends = centers_from_keys(end_keys, resolution_m=c.voxel_m)
            free = self.logodds.ray_codes(origin_m=T[:3, 3], endpoints_m=ends)
            self.logodds.integrate(hit_keys=keys[occ], hit_counts=counts[occ], free_codes=free, endpoint_keys=end_keys)
        else:
            self.parts.append((keys, counts, occ))
        for f in fp.fruits:
            self.fruits.append(FruitSphere(id=f.id, key=f.key, center_m=apply(T, f.center_m), radius_m=f.radius_m,
                                           annotation_id=f.annotation_id, source=f.source))
        cap = self.cloud_max_per_frame
        step = int(math.ceil(len(pts) / cap)) if cap and len(pts) > cap else 1
        self.cloud.append((pts[::step], fp.classes[::step], fp.fruit_ids[::step]))
        self.frames.append(fp.key)

    def finish(self) -> Workspace:
        c = self.config
        if self.logodds is not None:
            tree = self.logodds.octree()
        else:
            keys, counts, occ = ot.union_counts(self.parts)
            keys, counts = keys[occ], counts[occ]
            tree = ot.Octree.from_keys(keys, resolution_m=c.voxel_m, counts=counts.sum(axis=1),
                                       class_ids=ot.voxel_class(counts, branch_share=c.branch_share))
        removed = 0
        if self.fruits and c.clearance_m >= 0 and len(tree):
            near = boxes.near_spheres(tree.centers_m, size_m=c.voxel_m,
                                   sphere_centers_m=np.array([f.center_m for f in self.fruits]),
                                   sphere_radii_m=np.array([f.radius_m for f in self.fruits]), clearance_m=c.clearance_m)
            drop = near & tree.occupied
            removed = int(drop.sum())
            tree = tree.subset(~drop)
        occ_tree = tree.occupied_only()
        obstacles = boxes.boxes_by_class(occ_tree.keys, occ_tree.class_ids, resolution_m=c.voxel_m)
        if self.cloud:
            cloud = np.concatenate([p for p, _, _ in self.cloud])
            cls = np.concatenate([k for _, k, _ in self.cloud])
            fids = np.concatenate([f for _, _, f in self.cloud])
        else:
            cloud, cls, fids = np.zeros((0, 3), np.float32), np.zeros(0, np.uint8), np.zeros(0, np.int32)
        if len(cloud) > self.cloud_max_points:  # a long fusion: keep an even subsample for cloud.ply
            step = int(math.ceil(len(cloud) / self.cloud_max_points))
            cloud, cls, fids = cloud[::step], cls[::step], fids[::step]
        return Workspace(frame_id=self.frame_id, config=c, octree=tree, removed=removed, obstacles=obstacles,
                         fruits=self.fruits, cloud_m=cloud, cloud_classes=cls, cloud_fruit_ids=fids,
                         frames=self.frames, points_in=self.points_in)


__all__ = ["Workspace", "WorkspaceBuilder"]
