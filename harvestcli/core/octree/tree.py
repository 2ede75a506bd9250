"""Occupancy octrees on OctoMap's key grid (`keys.py`): the known leaves, their hierarchy, point counting.

- `voxelize`: points (+ per-point class) → occupied keys with per-class counts (np.bincount on a dense local
  grid, np.unique on packed keys when the extent is too large); `union_counts` fuses frames; `voxel_class`.
- `Octree`: the known leaves (occupied or free) with counts, class and log-odds; `levels()` is the hierarchy
  (from the sorted leaf codes by prefix shifts), `root_node()` the smallest cube holding every leaf; `to_bt()` /
  `read_bt` are OctoMap's binary format (`bt.py`).

Siblings: `sensor.py` (OctoMap's log-odds sensor model and ray casting), `boxes.py` (fruit clearance, obstacle
boxes), `workspace/` (the build-octree stage that uses all of them).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from harvestcli.core.errors import GeometryError
from harvestcli.core.octree import bt
from harvestcli.core.octree.keys import (
    TREE_DEPTH,
    TREE_MAX_VAL,
    centers_from_keys,
    keys_from_morton,
    keys_from_points,
    morton_from_keys,
)

CLASS_NAMES: tuple[str, ...] = ("branch", "leaf", "other")
FREE_CLASS = 255  # class id of free leaves (log-odds mode)


# -- counting -----------------------------------------------------------------------------------------------------

DENSE_CELLS_MAX = 1 << 24


def voxelize(points: np.ndarray, *, resolution_m: float, classes: np.ndarray | None = None,
             n_classes: int = len(CLASS_NAMES)) -> tuple[np.ndarray, np.ndarray]:
    """Points (and their class ids) → (keys (M, 3) int64, counts (M, n_classes) int64) of every non-empty voxel.

    Keys are sorted in C order of (x, y, z). A dense bincount over the points' bounding grid when it holds at
    most DENSE_CELLS_MAX cells (one pass, no sort), else np.unique on packed keys.
    """
    keys = keys_from_points(points, resolution_m=resolution_m)
    if len(keys) == 0:
        return np.zeros((0, 3), np.int64), np.zeros((0, n_classes), np.int64)
    cls = np.zeros(len(keys), np.int64) if classes is None else np.asarray(classes, dtype=np.int64)
    if len(cls) != len(keys):
        raise GeometryError(f"{len(keys)} points but {len(cls)} classes")
    lo = keys.min(axis=0)
    dims = keys.max(axis=0) - lo + 1
    cells = int(dims[0]) * int(dims[1]) * int(dims[2])
    local = keys - lo
    linear = (local[:, 0] * dims[1] + local[:, 1]) * dims[2] + local[:, 2]
    if cells * n_classes <= DENSE_CELLS_MAX:
        flat = np.bincount(linear * n_classes + cls, minlength=cells * n_classes).reshape(cells, n_classes)
        cell_ids = np.flatnonzero(flat.any(axis=1))
        counts = flat[cell_ids]
    else:
        cell_ids, inverse = np.unique(linear, return_inverse=True)
        counts = np.bincount(inverse * n_classes + cls, minlength=len(cell_ids) * n_classes).reshape(-1, n_classes)
    out = np.stack([cell_ids // (dims[1] * dims[2]), (cell_ids // dims[2]) % dims[1], cell_ids % dims[2]], axis=1)
    return out + lo, counts.astype(np.int64)


def voxel_class(counts: np.ndarray, *, branch_share: float = 0.2) -> np.ndarray:
    """(M, C) per-class counts → (M,) class ids: branch when at least `branch_share` of the points are branch
    points (thin branches are easily outnumbered by the leaves around them), else the most common class."""
    c = np.asarray(counts)
    total = np.maximum(c.sum(axis=1), 1)
    out = np.argmax(c, axis=1).astype(np.uint8)
    out[c[:, 0] >= branch_share * total] = 0
    return out


def union_counts(parts: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], *, n_classes: int = len(CLASS_NAMES)
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fuse per-frame (keys, counts, occupied) into one: counts summed, occupied if occupied in any frame."""
    parts = list(parts)
    if not parts:
        return np.zeros((0, 3), np.int64), np.zeros((0, n_classes), np.int64), np.zeros(0, bool)
    codes = np.concatenate([morton_from_keys(p[0]) for p in parts])
    counts = np.concatenate([p[1] for p in parts])
    occ = np.concatenate([p[2] for p in parts]).astype(np.int64)
    uniq, inverse = np.unique(codes, return_inverse=True)
    summed = np.zeros((len(uniq), n_classes), np.int64)
    np.add.at(summed, inverse, counts)
    any_occ = np.bincount(inverse, weights=occ, minlength=len(uniq)) > 0
    return keys_from_morton(uniq), summed, any_occ


# -- the octree ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Octree:
    """Known leaves at the finest depth (16), sorted by Morton code, with their state.

    `occupied` False means known free (log-odds mode); `counts` are points per leaf, `class_ids` index
    CLASS_NAMES (FREE_CLASS for free leaves), `log_odds` the fused log-odds (None for count mode).
    """

    resolution_m: float
    codes: np.ndarray
    occupied: np.ndarray
    counts: np.ndarray
    class_ids: np.ndarray
    log_odds: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if not (self.resolution_m > 0 and math.isfinite(self.resolution_m)):
            raise GeometryError(f"octree resolution must be a positive number of metres, got {self.resolution_m}")
        n = len(self.codes)
        for name in ("occupied", "counts", "class_ids"):
            if len(getattr(self, name)) != n:
                raise GeometryError(f"octree: {name} has {len(getattr(self, name))} entries for {n} leaves")
        if n > 1 and not np.all(np.diff(self.codes.astype(np.uint64)) > 0):
            raise GeometryError("octree leaf codes must be sorted and unique")

    @classmethod
    def from_keys(cls, keys: np.ndarray, *, resolution_m: float, occupied: np.ndarray | None = None,
                  counts: np.ndarray | None = None, class_ids: np.ndarray | None = None,
                  log_odds: np.ndarray | None = None) -> Octree:
        """Leaves given by (M, 3) unique keys (any order) and optional per-leaf values."""
        keys = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
        codes = morton_from_keys(keys)
        order = np.argsort(codes, kind="stable")
        m = len(keys)

        def pick(a: np.ndarray | None, default: np.ndarray) -> np.ndarray:
            return (default if a is None else np.asarray(a))[order]

        return cls(resolution_m=float(resolution_m), codes=codes[order],
                   occupied=pick(occupied, np.ones(m, bool)).astype(bool),
                   counts=pick(counts, np.zeros(m, np.int64)).astype(np.int64),
                   class_ids=pick(class_ids, np.full(m, 2, np.uint8)).astype(np.uint8),
                   log_odds=None if log_odds is None else np.asarray(log_odds, dtype=np.float32)[order])

    # views ---------------------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.codes)

    @property
    def keys(self) -> np.ndarray:
        return keys_from_morton(self.codes)

    @property
    def centers_m(self) -> np.ndarray:
        return centers_from_keys(self.keys, resolution_m=self.resolution_m)

    def subset(self, keep: np.ndarray) -> Octree:
        keep = np.asarray(keep)
        return Octree(resolution_m=self.resolution_m, codes=self.codes[keep], occupied=self.occupied[keep],
                      counts=self.counts[keep], class_ids=self.class_ids[keep],
                      log_odds=None if self.log_odds is None else self.log_odds[keep])

    def occupied_only(self) -> Octree:
        return self.subset(self.occupied)

    # hierarchy -----------------------------------------------------------------------------------------------
    def levels(self) -> list[np.ndarray]:
        """Sorted unique node codes per depth 0 (the root, code 0) .. 16 (the leaves): parents by prefix shift."""
        if "levels" not in self._cache:
            levels = [self.codes.astype(np.uint64)]
            for _ in range(TREE_DEPTH):
                parent = levels[-1] >> np.uint64(3)
                if len(parent):
                    keep = np.ones(len(parent), bool)
                    keep[1:] = parent[1:] != parent[:-1]  # sorted input: unique without a sort
                    parent = parent[keep]
                levels.append(parent)
            self._cache["levels"] = levels[::-1]
        return self._cache["levels"]

    def node_count(self) -> int:
        """Nodes of the unpruned tree (root, inner nodes and leaves)."""
        return int(sum(len(level) for level in self.levels())) if len(self) else 0

    def root_node(self) -> tuple[int, np.ndarray, float]:
        """The smallest octree node holding every leaf: (depth, its min corner in metres, edge length in metres).

        This is the root cube of the hierarchy that covers the points; above it the tree is a single chain up to
        OctoMap's global root."""
        if not len(self):
            raise GeometryError("the octree is empty")
        levels = self.levels()
        depth = max(d for d in range(TREE_DEPTH + 1) if len(levels[d]) == 1)
        shift = TREE_DEPTH - depth
        key_min = keys_from_morton(levels[depth][:1] << np.uint64(3 * shift))[0]
        size = self.resolution_m * (1 << shift)
        return depth, (key_min - TREE_MAX_VAL) * self.resolution_m, size

    # OctoMap binary (bt.py) ---------------------------------------------------------------------------------
    def _bt_nodes(self, *, prune: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
        return bt.bt_nodes(self.codes, self.occupied, prune=prune)

    def bt_node_count(self, *, prune: bool = True) -> int:
        return bt.bt_node_count(self.codes, self.occupied, prune=prune)

    def bt_data(self, *, prune: bool = True) -> tuple[bytes, int]:
        """The binary node stream (every inner node's 16 child bits, depth first) and the node count."""
        return bt.bt_data(self.codes, self.occupied, prune=prune)

    def to_bt(self, *, prune: bool = True) -> bytes:
        """OctoMap's `.bt` (what `OcTree::writeBinary` writes, after toMaxLikelihood and prune)."""
        return bt.bt_bytes(self.codes, self.occupied, resolution_m=self.resolution_m, prune=prune)


def read_bt(data: bytes, *, source: object = "octree.bt") -> Octree:
    """Parse OctoMap's binary `.bt` into an Octree of leaves at depth 16 (pruned nodes expanded)."""
    res, codes, occ = bt.parse_bt(data, source=source)
    return Octree(resolution_m=res, codes=codes, occupied=occ, counts=np.zeros(len(codes), np.int64),
                  class_ids=np.where(occ, 2, FREE_CLASS).astype(np.uint8))


__all__ = ["CLASS_NAMES", "DENSE_CELLS_MAX", "FREE_CLASS", "Octree", "read_bt", "union_counts", "voxel_class",
           "voxelize"]
