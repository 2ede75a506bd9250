"""Obstacles from occupied voxels: the clearance around fruit spheres and greedy axis-aligned box merging."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from harvestcli.core.octree.keys import TREE_MAX_VAL
from harvestcli.core.octree.tree import CLASS_NAMES


def near_spheres(centers_m: np.ndarray, *, size_m: float, sphere_centers_m: np.ndarray, sphere_radii_m: np.ndarray,
                 clearance_m: float, chunk: int = 4096) -> np.ndarray:
    """(M,) bool: voxels (cubes of edge size_m around centers_m) whose nearest point lies within clearance_m of a
    sphere's surface, i.e. distance(cube, sphere centre) - radius < clearance_m."""
    c = np.asarray(centers_m, dtype=np.float64).reshape(-1, 3)
    sc = np.asarray(sphere_centers_m, dtype=np.float64).reshape(-1, 3)
    sr = np.asarray(sphere_radii_m, dtype=np.float64).reshape(-1)
    out = np.zeros(len(c), bool)
    if not len(c) or not len(sc):
        return out
    half = size_m / 2
    for s in range(0, len(sc), chunk):
        gap = np.maximum(np.abs(c[:, None, :] - sc[None, s:s + chunk, :]) - half, 0.0)
        dist = np.sqrt((gap * gap).sum(axis=2)) - sr[None, s:s + chunk]
        out |= (dist < clearance_m).any(axis=1)
    return out


def merge_boxes(keys: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Greedy box merging: cover the voxels `keys` (M, 3) exactly with axis-aligned boxes of voxels.

    Seeds in C order of (x, y, z); each box grows along z, then y, then x while the grown face is fully
    occupied and not yet covered. Returns [(key_min, key_max)] with inclusive integer bounds. The loop is per
    box, not per voxel or point."""
    k = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
    if not len(k):
        return []
    lo = k.min(axis=0)
    dims = k.max(axis=0) - lo + 1
    grid = np.zeros(tuple(int(d) for d in dims), bool)
    local = k - lo
    grid[local[:, 0], local[:, 1], local[:, 2]] = True
    boxes = []
    X, Y, Z = grid.shape
    for flat in np.flatnonzero(grid.ravel()):
        i, j, kk = np.unravel_index(flat, grid.shape)
        if not grid[i, j, kk]:
            continue
        run = grid[i, j, kk:]
        k1 = kk + (int(np.argmin(run)) if not run.all() else len(run)) - 1
        j1 = j
        while j1 + 1 < Y and grid[i, j1 + 1, kk:k1 + 1].all():
            j1 += 1
        i1 = i
        while i1 + 1 < X and grid[i1 + 1, j:j1 + 1, kk:k1 + 1].all():
            i1 += 1
        grid[i:i1 + 1, j:j1 + 1, kk:k1 + 1] = False
        boxes.append((lo + np.array([i, j, kk]), lo + np.array([i1, j1, k1])))
    return boxes


def boxes_by_class(keys: np.ndarray, class_ids: np.ndarray, *, resolution_m: float,
                   names: Sequence[str] = CLASS_NAMES) -> list[dict]:
    """Obstacle boxes per class: [{id, class, min_m, max_m}] in metres, ids from 0."""
    out: list[dict] = []
    k = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
    cls = np.asarray(class_ids)
    for c in sorted(set(int(v) for v in cls)):
        if c >= len(names):
            continue
        for kmin, kmax in merge_boxes(k[cls == c]):
            out.append({"id": len(out), "class": names[c],
                        "min_m": [round(float(v), 6) for v in (kmin - TREE_MAX_VAL) * resolution_m],
                        "max_m": [round(float(v), 6) for v in (kmax + 1 - TREE_MAX_VAL) * resolution_m]})
    return out


__all__ = ["boxes_by_class", "merge_boxes", "near_spheres"]
