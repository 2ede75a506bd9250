"""Obstacle boxes in the base frame and exact segment–box distances (vectorised over segments × boxes).

A capsule (segment p0–p1 with radius r) hits an axis-aligned box when the segment's distance to the box is
below r; a bare segment (r = 0) hits it when the distance is 0 (touching counts).

Distance of a segment to a box: f(t) = dist(p0 + t(p1 - p0), box)² is convex and piecewise quadratic in t; its
pieces change where the moving point crosses one of the 6 slab planes. The minimum over [0, 1] is either at a
piece boundary (0, 1, a crossing) or at the stationary point of the quadratic of the piece that holds it, so
evaluating f at those at most 15 candidates gives the exact minimum (up to round-off), with no iteration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from harvestcli.core.geometry.transforms import apply


@dataclass(frozen=True)
class Obstacles:
    """Axis-aligned boxes: ids (B,), classes (B,), min_m (B, 3), max_m (B, 3), all in one frame."""

    ids: tuple[Any, ...]
    classes: tuple[str, ...]
    min_m: np.ndarray
    max_m: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.min_m, dtype=np.float64).reshape(-1, 3)
        hi = np.asarray(self.max_m, dtype=np.float64).reshape(-1, 3)
        if lo.shape != hi.shape or len(self.ids) != len(lo) or len(self.classes) != len(lo):
            raise ValueError("Obstacles: ids, classes, min_m and max_m must have the same length")
        object.__setattr__(self, "min_m", lo)
        object.__setattr__(self, "max_m", hi)

    def __len__(self) -> int:
        return len(self.ids)

    @staticmethod
    def empty() -> Obstacles:
        return Obstacles((), (), np.zeros((0, 3)), np.zeros((0, 3)))

    def concat(self, other: Obstacles) -> Obstacles:
        return Obstacles(self.ids + other.ids, self.classes + other.classes,
                         np.vstack([self.min_m, other.min_m]), np.vstack([self.max_m, other.max_m]))


def corners(min_m: np.ndarray, max_m: np.ndarray) -> np.ndarray:
    """The 8 corners of each box: (B, 8, 3)."""
    lo, hi = np.asarray(min_m, dtype=np.float64), np.asarray(max_m, dtype=np.float64)
    bits = np.array([[(k >> 0) & 1, (k >> 1) & 1, (k >> 2) & 1] for k in range(8)], dtype=bool)
    return np.where(bits[None], hi[:, None, :], lo[:, None, :])


def transform_boxes(obstacles: Obstacles, T_to_from: np.ndarray) -> Obstacles:
    """Boxes given in frame `from` as axis-aligned boxes in frame `to`: the 8 corners are mapped with
    `T_to_from` and their bounding box is taken. That box contains the rotated one (it is larger unless the
    rotation is a multiple of 90° about the axes), so the collision checks err on the safe side."""
    if len(obstacles) == 0:
        return obstacles
    pts = apply(np.asarray(T_to_from, dtype=np.float64), corners(obstacles.min_m, obstacles.max_m).reshape(-1, 3))
    pts = pts.reshape(-1, 8, 3)
    return Obstacles(obstacles.ids, obstacles.classes, pts.min(axis=1), pts.max(axis=1))


def point_box_sq_distance(points: np.ndarray, min_m: np.ndarray, max_m: np.ndarray) -> np.ndarray:
    """Squared distance of points (..., 3) to boxes broadcast against them: shape (...)."""
    d = np.maximum(np.maximum(min_m - points, points - max_m), 0.0)
    return np.einsum("...i,...i->...", d, d)


def segment_box_distance(p0: np.ndarray, p1: np.ndarray, min_m: np.ndarray, max_m: np.ndarray) -> np.ndarray:
    """Exact distance of every segment p0[i]–p1[i] (S, 3) to every box [min_m[j], max_m[j]] (B, 3): (S, B)."""
    p0 = np.asarray(p0, dtype=np.float64).reshape(-1, 3)[:, None, :]  # (S, 1, 3)
    p1 = np.asarray(p1, dtype=np.float64).reshape(-1, 3)[:, None, :]
    lo = np.asarray(min_m, dtype=np.float64).reshape(-1, 3)[None]  # (1, B, 3)
    hi = np.asarray(max_m, dtype=np.float64).reshape(-1, 3)[None]
    S, B = p0.shape[0], lo.shape[1]
    if S == 0 or B == 0:
        return np.zeros((S, B))
    d = p1 - p0  # (S, 1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(np.abs(d) > 1e-300, 1.0 / d, np.inf)
        t_lo = (lo - p0) * inv  # where each coordinate crosses the slab planes
        t_hi = (hi - p0) * inv
    cross = np.concatenate([t_lo, t_hi], axis=2)  # (S, B, 6)
    cross = np.where(np.isfinite(cross), np.clip(cross, 0.0, 1.0), 0.0)
    bounds = np.sort(np.concatenate([np.zeros((S, B, 1)), np.ones((S, B, 1)), cross], axis=2), axis=2)  # (S, B, 8)
    # Per piece [bounds[k], bounds[k+1]]: which side of the slab each coordinate is on at its middle fixes the
    # quadratic sum over outside coordinates of (p0_i + t d_i - b_i)², minimised at t* = -Σ d_i (p0_i - b_i) / Σ d_i².
    mid = 0.5 * (bounds[..., :-1] + bounds[..., 1:])  # (S, B, 7)
    pos = p0[:, :, None, :] + mid[..., None] * d[:, :, None, :]  # (S, B, 7, 3)
    below = pos < lo[:, :, None, :]
    above = pos > hi[:, :, None, :]
    bound = np.where(below, lo[:, :, None, :], hi[:, :, None, :])
    outside = below | above
    dd = np.broadcast_to(d[:, :, None, :], pos.shape)
    rel = p0[:, :, None, :] - bound
    num = -np.sum(np.where(outside, dd * rel, 0.0), axis=3)
    den = np.sum(np.where(outside, dd * dd, 0.0), axis=3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_star = np.where(den > 0, num / den, mid)
    t_star = np.clip(t_star, bounds[..., :-1], bounds[..., 1:])
    cand = np.concatenate([bounds, t_star], axis=2)  # (S, B, 15)
    pts = p0[:, :, None, :] + cand[..., None] * d[:, :, None, :]
    sq = point_box_sq_distance(pts, lo[:, :, None, :], hi[:, :, None, :])
    return np.sqrt(sq.min(axis=2))


def capsule_hits(p0: np.ndarray, p1: np.ndarray, radius_m: float, obstacles: Obstacles) -> np.ndarray:
    """(S, B) bool: does the capsule of each segment (radius_m; 0 for the bare segment) touch each box."""
    dist = segment_box_distance(p0, p1, obstacles.min_m, obstacles.max_m)
    return dist <= radius_m if radius_m > 0 else dist <= 1e-12


__all__ = ["Obstacles", "capsule_hits", "corners", "point_box_sq_distance", "segment_box_distance",
           "transform_boxes"]
