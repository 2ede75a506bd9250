"""OctoMap's key grid: metres ↔ voxel keys ↔ 48-bit Morton codes (OctoMap's `OcTreeKey` and child order).

The grid has 16 levels; a voxel's key on each axis is `floor(coord / resolution) + 32768` (so the key grid is
centred at 0 and spans ±32768 voxels, ±1638 m at 5 cm), and a voxel's centre is `(key - 32768 + 0.5) *
resolution`. Keys are interleaved into Morton codes (x in bit 0 of each triplet, then y, then z), which is
exactly OctoMap's child order: the child index of a node at depth d is `(code >> 3 * (15 - d)) & 7` =
x_bit + 2 y_bit + 4 z_bit. So a node's code at depth d is the leaf code shifted right by `3 * (16 - d)`.
"""

from __future__ import annotations

import numpy as np

from harvestcli.core.errors import GeometryError

TREE_DEPTH = 16
TREE_MAX_VAL = 1 << (TREE_DEPTH - 1)  # 32768: key of the cell whose lower corner is the origin
KEY_LIMIT = 1 << TREE_DEPTH


def keys_from_points(points: np.ndarray, *, resolution_m: float) -> np.ndarray:
    """(N, 3) metres → (N, 3) int64 OctoMap keys (floor(coord / res) + 32768); GeometryError outside the grid."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    keys = np.floor(pts * (1.0 / resolution_m)).astype(np.int64)
    keys += TREE_MAX_VAL
    if len(keys) and (keys.min() < 0 or keys.max() >= KEY_LIMIT):
        limit = TREE_MAX_VAL * resolution_m
        raise GeometryError(f"points lie outside the octree's ±{limit:.0f} m grid at {resolution_m} m resolution")
    return keys


def centers_from_keys(keys: np.ndarray, *, resolution_m: float) -> np.ndarray:
    """(N, 3) keys → (N, 3) voxel centres in metres."""
    return (np.asarray(keys, dtype=np.float64) - TREE_MAX_VAL + 0.5) * resolution_m


def _spread(v: np.ndarray) -> np.ndarray:
    x = v.astype(np.uint64) & np.uint64(0xFFFF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x0000FF0000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x00F00F00F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x0C30C30C30C3)
    x = (x | (x << np.uint64(2))) & np.uint64(0x249249249249)
    return x


def _compact(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.uint64) & np.uint64(0x249249249249)
    x = (x | (x >> np.uint64(2))) & np.uint64(0x0C30C30C30C3)
    x = (x | (x >> np.uint64(4))) & np.uint64(0x00F00F00F00F)
    x = (x | (x >> np.uint64(8))) & np.uint64(0x0000FF0000FF)
    x = (x | (x >> np.uint64(16))) & np.uint64(0xFFFF)
    return x.astype(np.int64)


def morton_from_keys(keys: np.ndarray) -> np.ndarray:
    """(N, 3) keys in [0, 65536) → (N,) uint64 Morton codes (x in the lowest bit of each triplet)."""
    k = np.asarray(keys).reshape(-1, 3)
    return _spread(k[:, 0]) | (_spread(k[:, 1]) << np.uint64(1)) | (_spread(k[:, 2]) << np.uint64(2))


def keys_from_morton(codes: np.ndarray) -> np.ndarray:
    """(N,) Morton codes → (N, 3) int64 keys."""
    c = np.asarray(codes, dtype=np.uint64)
    return np.stack([_compact(c), _compact(c >> np.uint64(1)), _compact(c >> np.uint64(2))], axis=1)


__all__ = ["KEY_LIMIT", "TREE_DEPTH", "TREE_MAX_VAL", "centers_from_keys", "keys_from_morton", "keys_from_points",
           "morton_from_keys"]
