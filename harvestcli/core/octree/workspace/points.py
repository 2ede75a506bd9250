"""Classified points of one RGB-D frame and the fruit spheres estimated from them.

Points of one frame (camera optical frame, metres), from its depth and the predictions' masks:
- fruit: pixels of an apple instance mask (or semantic class 1), kept apart, per instance (cloud.ply and the
  fruit spheres when no `fruits.json` is given);
- branch: semantic class 2;
- leaf: every other pixel with valid depth in (0, max_range] that is *canopy*, i.e. whose depth lies within
  `canopy_band_m` of the frame's canopy depth, the median depth of its fruit and branch pixels. The semantic
  masks have no leaf class (leaves are 0 there, as sky, ground and the far row are), so "non-background"
  is decided by depth: the range cut drops the far row and the sky (no depth), the canopy band drops
  the ground and anything well in front of or behind the tree row. With fewer than 50 fruit and
  branch pixels the band is not applied (range only);
- other: when a frame has no semantic mask, its non-fruit points cannot be told apart: class "other".

Fruit spheres: from `fruits.json` (status ok) when given, else estimated from each mask's points: radius from
the mask's lateral extent (robust 5–95 % range), centre = centroid of the visible surface pushed back by
radius/2 along the viewing ray (the centroid of a visible hemisphere lies r/2 in front of the centre).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvestcli.core.errors import InputError, UsageError
from harvestcli.core.records import Frame

BRANCH, LEAF, OTHER, FRUIT = 0, 1, 2, 3
POINT_CLASS_NAMES = ("branch", "leaf", "other", "fruit")
MODES = ("count", "logodds")
MIN_CANOPY_PIXELS = 50


@dataclass(frozen=True, kw_only=True)
class WorkspaceConfig:
    voxel_m: float = 0.05
    min_points: int = 50
    clearance_m: float = 0.10
    mode: str = "count"
    max_range_m: float = 1.5
    min_range_m: float = 0.1
    canopy_band_m: float | None = 0.5
    branch_share: float = 0.2

    def __post_init__(self) -> None:
        if not (0.001 <= self.voxel_m <= 10):
            raise UsageError(f"--voxel must be between 0.001 and 10 m, got {self.voxel_m}")
        if self.min_points < 1:
            raise UsageError(f"--min-points must be at least 1, got {self.min_points}")
        if self.clearance_m < 0:
            raise UsageError(f"--clearance must not be negative, got {self.clearance_m}")
        if self.mode not in MODES:
            raise UsageError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not (self.max_range_m > self.min_range_m >= 0):
            raise UsageError(f"--max-range must be above {self.min_range_m} m, got {self.max_range_m}")
        if self.canopy_band_m is not None and self.canopy_band_m <= 0:
            raise UsageError(f"--canopy-band must be positive, got {self.canopy_band_m}")

    def to_dict(self) -> dict[str, Any]:
        return {"voxel_m": self.voxel_m, "min_points": self.min_points, "clearance_m": self.clearance_m,
                "mode": self.mode, "max_range_m": self.max_range_m, "canopy_band_m": self.canopy_band_m}


@dataclass(frozen=True, kw_only=True)
class FruitSphere:
    id: int
    key: str
    center_m: np.ndarray  # (3,) in the frame it is expressed in
    radius_m: float
    annotation_id: int | None = None
    source: str = "mask"  # "mask" (estimated here) or "fruits" (fruits.json)


@dataclass(kw_only=True, eq=False)
class FramePoints:
    """Classified points of one frame in its camera frame: classes BRANCH/LEAF/OTHER/FRUIT, fruit_ids for FRUIT."""

    key: str
    stamp_ns: int
    frame_id: str
    points_m: np.ndarray  # (N, 3) float32
    classes: np.ndarray  # (N,) uint8
    fruit_ids: np.ndarray  # (N,) int32, -1 for non-fruit
    fruits: list[FruitSphere] = field(default_factory=list)
    canopy_depth_m: float | None = None


def sphere_from_points(points_m: np.ndarray) -> tuple[np.ndarray, float] | None:
    """A rough fruit sphere from its visible surface points (see the module docstring); None when < 10 points."""
    p = np.asarray(points_m, dtype=np.float64)
    if len(p) < 10:
        return None
    z_med = float(np.median(p[:, 2]))
    p = p[np.abs(p[:, 2] - z_med) < 0.08]  # drop flying pixels at the mask's edge
    if len(p) < 10:
        return None
    lo, hi = np.percentile(p[:, :2], [5, 95], axis=0)
    r = float(np.clip(np.mean(hi - lo) / 2 / 0.9, 0.015, 0.10))
    centroid = p.mean(axis=0)
    ray = centroid / max(np.linalg.norm(centroid), 1e-9)
    return centroid + ray * (r / 2), r


def frame_points(frame: Frame, *, apple_masks: list[tuple[int, np.ndarray]], semantic: np.ndarray | None,
                 config: WorkspaceConfig, fruits: list[FruitSphere] | None = None,
                 source: object = None) -> FramePoints:
    """Classify the valid depth pixels of `frame` (module docstring) into camera-frame points."""
    from harvestcli.core.geometry.camera import deproject_pixels

    where = source or frame.source or frame.key
    if frame.depth is None:
        raise InputError(where, f"frame {frame.key!r} has no depth: build-octree needs RGB-D frames "
                                "(folders: --depth-dir)")
    if frame.intrinsics is None:
        raise InputError(where, f"frame {frame.key!r} has no intrinsics (folders: --intrinsics camera.yaml)")
    H, W = frame.depth.shape
    depth = frame.depth
    valid = np.isfinite(depth) & (depth > config.min_range_m) & (depth <= config.max_range_m)
    fruit_id = np.full((H, W), -1, np.int32)
    for ann_id, mask in apple_masks:
        if mask.shape != (H, W):
            raise InputError(where, f"annotation {ann_id}'s mask is {mask.shape[1]}x{mask.shape[0]}, the frame "
                                    f"{frame.key!r} is {W}x{H}")
        fruit_id[mask & (fruit_id < 0)] = ann_id
    if semantic is not None and semantic.shape != (H, W):
        raise InputError(where, f"semantic mask is {semantic.shape[1]}x{semantic.shape[0]}, the frame "
                                f"{frame.key!r} is {W}x{H}")
    is_fruit = fruit_id >= 0
    if semantic is not None:
        is_fruit |= semantic == 1
        is_branch = (semantic == 2) & ~is_fruit
    else:
        is_branch = np.zeros((H, W), bool)
    cls = np.full((H, W), 255, np.uint8)
    cls[valid & is_fruit] = FRUIT
    cls[valid & is_branch] = BRANCH
    rest = valid & ~is_fruit & ~is_branch
    anchor = depth[valid & (is_fruit | is_branch)]
    canopy = float(np.median(anchor)) if len(anchor) >= MIN_CANOPY_PIXELS else None
    if canopy is not None and config.canopy_band_m is not None:
        rest &= np.abs(depth - canopy) <= config.canopy_band_m
    cls[rest] = LEAF if semantic is not None else OTHER
    v, u = np.nonzero(cls != 255)
    pts = deproject_pixels(u, v, depth[v, u], frame.intrinsics).astype(np.float32)
    classes = cls[v, u]
    fids = np.where(classes == FRUIT, fruit_id[v, u], -1).astype(np.int32)
    if fruits is None:
        fruits = []
        for ann_id, _ in apple_masks:
            sel = fids == ann_id
            est = sphere_from_points(pts[sel])
            if est is not None:
                fruits.append(FruitSphere(id=int(ann_id), key=frame.key, center_m=est[0], radius_m=est[1],
                                          annotation_id=int(ann_id), source="mask"))
    return FramePoints(key=frame.key, stamp_ns=frame.stamp_ns, frame_id=frame.frame_id or "camera", points_m=pts,
                       classes=classes, fruit_ids=fids, fruits=list(fruits), canopy_depth_m=canopy)


__all__ = ["BRANCH", "FRUIT", "FramePoints", "FruitSphere", "LEAF", "MIN_CANOPY_PIXELS", "MODES", "OTHER",
           "POINT_CLASS_NAMES", "WorkspaceConfig", "frame_points", "sphere_from_points"]
