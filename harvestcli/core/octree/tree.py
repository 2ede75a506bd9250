"""Occupancy octrees on OctoMap's key grid: counting, log-odds fusion, clearance, obstacle boxes, `.bt` I/O.

The grid is OctoMap's: 16 levels, a voxel's key on each axis is `floor(coord / resolution) + 32768` (so the
key grid is centred at 0 and spans ±32768 voxels, ±1638 m at 5 cm), and a voxel's centre is
`(key - 32768 + 0.5) * resolution`. Keys are interleaved into 48-bit Morton codes (x in bit 0 of each
triplet, then y, then z), which is exactly OctoMap's child order: the child index of a node at depth d is
`(code >> 3 * (15 - d)) & 7` = x_bit + 2 y_bit + 4 z_bit. So a node's code at depth d is the leaf code shifted
right by `3 * (16 - d)`, and the whole hierarchy (root, inner nodes, leaves) follows from the sorted leaf codes by
prefix shifts, with no Python loop per point or per node.

- `voxelize`: points (+ per-point class) → occupied keys with per-class counts (np.bincount on a dense local
  grid, np.unique on packed keys when the extent is too large).
- `Octree`: the known leaves (occupied or free) with counts, class and log-odds; `levels()` is the hierarchy,
  `root_node()` the smallest cube holding every leaf; `to_bt()` writes OctoMap's binary format exactly as
  `OccupancyOcTreeBase::writeBinary` does (max-likelihood, pruned, 2 bits per child, depth-first), and
  `read_bt` reads it back.
- `LogOddsMap`: OctoMap's sensor model (hit 0.7, miss 0.4, clamping 0.12/0.97, threshold 0.5), one update per
  voxel per scan, occupied winning over free within a scan, free space from rays sampled every resolution/2.
- `remove_near_spheres`: clearance around fruit; `merge_boxes`: greedy axis-aligned box merging.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from harvestcli.core.errors import GeometryError, InputError

TREE_DEPTH = 16
TREE_MAX_VAL = 1 << (TREE_DEPTH - 1)  # 32768: key of the cell whose lower corner is the origin
KEY_LIMIT = 1 << TREE_DEPTH
CLASS_NAMES: tuple[str, ...] = ("branch", "leaf", "other")
FREE_CLASS = 255  # class id of free leaves (log-odds mode)
BT_HEADER = "# Octomap OcTree binary file"

# child states in the binary stream (2 bits per child, child i at bits 2i, 2i+1 of a little-endian uint16)
_UNKNOWN, _FREE, _OCCUPIED, _INNER = 0, 1, 2, 3


def logodds(p: float) -> float:
    return math.log(p / (1.0 - p))


# -- keys and Morton codes ----------------------------------------------------------------------------------------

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
                  log_odds: np.ndarray | None = None) -> "Octree":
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

    def subset(self, keep: np.ndarray) -> "Octree":
        keep = np.asarray(keep)
        return Octree(resolution_m=self.resolution_m, codes=self.codes[keep], occupied=self.occupied[keep],
                      counts=self.counts[keep], class_ids=self.class_ids[keep],
                      log_odds=None if self.log_odds is None else self.log_odds[keep])

    def occupied_only(self) -> "Octree":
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

    # OctoMap binary ------------------------------------------------------------------------------------------
    def _bt_nodes(self, *, prune: bool) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per depth 0..16: node codes and states (_FREE, _OCCUPIED or _INNER), pruned as OctoMap's prune()."""
        codes = self.codes.astype(np.uint64)
        states = np.where(self.occupied, _OCCUPIED, _FREE).astype(np.uint8)
        out_codes: list[np.ndarray] = [codes]
        out_states: list[np.ndarray] = [states]
        for depth in range(TREE_DEPTH - 1, -1, -1):
            child_codes, child_states = out_codes[0], out_states[0]
            parent = child_codes >> np.uint64(3)
            starts = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]]) if len(parent) else np.zeros(0, np.int64)
            p_codes = parent[starts]
            p_states = np.full(len(p_codes), _INNER, np.uint8)
            if prune and depth > 0 and len(p_codes):  # OctoMap never prunes the root
                n_children = np.diff(np.r_[starts, len(parent)])
                s_min = np.minimum.reduceat(child_states, starts)
                s_max = np.maximum.reduceat(child_states, starts)
                collapse = (n_children == 8) & (s_min == s_max) & (s_min != _INNER)
                if collapse.any():
                    p_states[collapse] = s_min[collapse]
                    drop = np.repeat(collapse, n_children)
                    out_codes[0], out_states[0] = child_codes[~drop], child_states[~drop]
            out_codes.insert(0, p_codes)
            out_states.insert(0, p_states)
        return out_codes, out_states

    def bt_node_count(self, *, prune: bool = True) -> int:
        if not len(self):
            return 0
        codes, _ = self._bt_nodes(prune=prune)
        return int(sum(len(c) for c in codes))

    def bt_data(self, *, prune: bool = True) -> tuple[bytes, int]:
        """The binary node stream (every inner node's 16 child bits, depth first) and the node count."""
        if not len(self):
            return b"", 0
        codes, states = self._bt_nodes(prune=prune)
        inner_aligned, inner_depth, inner_bits = [], [], []
        for depth in range(TREE_DEPTH):
            child_codes, child_states = codes[depth + 1], states[depth + 1]
            parent_codes, parent_states = codes[depth], states[depth]
            inner = parent_states == _INNER
            if not inner.any():
                continue
            # every inner parent has children; children are sorted, so their parents are in order
            parent = child_codes >> np.uint64(3)
            starts = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]])
            child_idx = (child_codes & np.uint64(7)).astype(np.uint16)
            bits = child_states.astype(np.uint16) << (np.uint16(2) * child_idx)
            word = np.bitwise_or.reduceat(bits, starts)
            inner_codes = parent[starts]
            if len(inner_codes) != int(inner.sum()) or not np.array_equal(inner_codes, parent_codes[inner]):
                raise GeometryError("octree hierarchy is inconsistent")  # pragma: no cover - internal check
            inner_aligned.append(inner_codes << np.uint64(3 * (TREE_DEPTH - depth)))
            inner_depth.append(np.full(len(inner_codes), depth, np.int64))
            inner_bits.append(word)
        aligned = np.concatenate(inner_aligned)
        depth_arr = np.concatenate(inner_depth)
        words = np.concatenate(inner_bits)
        order = np.lexsort((depth_arr, aligned))  # pre-order: by left-aligned code, parents before children
        n_nodes = int(sum(len(c) for c in codes))
        return words[order].astype("<u2").tobytes(), n_nodes

    def to_bt(self, *, prune: bool = True) -> bytes:
        """OctoMap's `.bt` (what `OcTree::writeBinary` writes, after toMaxLikelihood and prune)."""
        data, n_nodes = self.bt_data(prune=prune)
        header = (f"{BT_HEADER}\n# (feel free to add / change comments, but leave the first line as it is!)\n#\n"
                  f"id OcTree\nsize {n_nodes}\nres {_cpp_double(self.resolution_m)}\ndata\n")
        return header.encode("ascii") + data


def _cpp_double(value: float) -> str:
    """A double as `std::ostream << double` prints it (6 significant digits, %g)."""
    return f"{value:g}"


# -- reading .bt --------------------------------------------------------------------------------------------------

def read_bt(data: bytes, *, source: object = "octree.bt") -> Octree:
    """Parse OctoMap's binary `.bt` into an Octree of leaves at depth 16 (pruned nodes expanded)."""
    lines_end = data.find(b"\ndata\n")
    if not data.startswith(BT_HEADER.encode()) or lines_end < 0:
        raise InputError(source, f"not an OctoMap binary file: expected '{BT_HEADER}' ... 'data'")
    header = data[:lines_end].decode("ascii", errors="replace")
    fields = dict(re.findall(r"^(id|size|res)\s+(\S+)\s*$", header, flags=re.MULTILINE))
    if fields.get("id") != "OcTree":
        raise InputError(source, f"tree type {fields.get('id')!r} is not OcTree")
    try:
        size, res = int(fields["size"]), float(fields["res"])
    except (KeyError, ValueError):
        raise InputError(source, "header lacks a valid 'size' or 'res' line") from None
    body = np.frombuffer(data[lines_end + 6:], dtype="<u2") if size else np.zeros(0, "<u2")
    leaf_codes: list[np.ndarray] = []
    leaf_occ: list[np.ndarray] = []
    n_nodes = 1 if size else 0
    pos = 0
    stack = [(0, 0)] if size else []  # (code, depth) of inner nodes, in stream order
    while stack:
        code, depth = stack.pop()
        if pos >= len(body):
            raise InputError(source, "the node stream ends early")
        word = int(body[pos])
        pos += 1
        inner_children = []
        for i in range(8):
            s = (word >> (2 * i)) & 3
            if s == _UNKNOWN:
                continue
            n_nodes += 1
            child = (code << 3) | i
            if s == _INNER:
                if depth + 1 >= TREE_DEPTH:
                    raise InputError(source, "an inner node at the finest depth")
                inner_children.append((child, depth + 1))
            else:
                shift = 3 * (TREE_DEPTH - depth - 1)
                span = np.arange(1 << shift, dtype=np.uint64)
                leaf_codes.append((np.uint64(child) << np.uint64(shift)) + span)
                leaf_occ.append(np.full(len(span), s == _OCCUPIED))
        stack.extend(reversed(inner_children))
    if pos != len(body):
        raise InputError(source, f"{len(body) - pos} node words left after the tree")
    if n_nodes != size:
        raise InputError(source, f"header says {size} nodes, the stream holds {n_nodes}")
    codes = np.concatenate(leaf_codes) if leaf_codes else np.zeros(0, np.uint64)
    occ = np.concatenate(leaf_occ) if leaf_occ else np.zeros(0, bool)
    order = np.argsort(codes, kind="stable")
    codes, occ = codes[order], occ[order]
    return Octree(resolution_m=res, codes=codes, occupied=occ, counts=np.zeros(len(codes), np.int64),
                  class_ids=np.where(occ, 2, FREE_CLASS).astype(np.uint8))


# -- log-odds fusion ----------------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class SensorModel:
    """OctoMap's defaults: hit 0.7, miss 0.4, clamping 0.1192 / 0.971 (≈ 0.12 / 0.97), threshold 0.5."""

    prob_hit: float = 0.7
    prob_miss: float = 0.4
    clamp_min: float = 0.1192
    clamp_max: float = 0.971
    occupancy_threshold: float = 0.5

    @property
    def hit(self) -> float:
        return logodds(self.prob_hit)

    @property
    def miss(self) -> float:
        return logodds(self.prob_miss)


class LogOddsMap:
    """Probabilistic occupancy over sorted Morton codes; `integrate` is one scan (one camera frame)."""

    def __init__(self, *, resolution_m: float, model: SensorModel | None = None, n_classes: int = len(CLASS_NAMES)):
        self.resolution_m = float(resolution_m)
        self.model = model or SensorModel()
        self.codes = np.zeros(0, np.uint64)
        self.log_odds = np.zeros(0, np.float32)
        self.class_counts = np.zeros((0, n_classes), np.int64)
        self.n_classes = n_classes

    def ray_codes(self, *, origin_m: np.ndarray, endpoints_m: np.ndarray, step_m: float | None = None) -> np.ndarray:
        """Unique codes of the voxels the rays origin → endpoint pass through, endpoint voxels excluded.

        Each ray is sampled every `step_m` (default resolution/2) from the origin up to the endpoint; a sample
        inside the ray's own endpoint voxel is dropped."""
        step = self.resolution_m / 2 if step_m is None else float(step_m)
        ends = np.asarray(endpoints_m, dtype=np.float64).reshape(-1, 3)
        o = np.asarray(origin_m, dtype=np.float64).reshape(3)
        if not len(ends):
            return np.zeros(0, np.uint64)
        d = ends - o
        length = np.linalg.norm(d, axis=1)
        n = np.floor(length / step).astype(np.int64)  # samples at t = 0, step, ..., < length
        n = np.maximum(n, 0)
        total = int(n.sum())
        if total == 0:
            return np.zeros(0, np.uint64)
        ray = np.repeat(np.arange(len(ends)), n)
        first = np.repeat(np.cumsum(n) - n, n)
        t = (np.arange(total) - first) * step
        unit = d / np.maximum(length, 1e-12)[:, None]
        samples = o + unit[ray] * t[:, None]
        sample_codes = morton_from_keys(keys_from_points(samples, resolution_m=self.resolution_m))
        end_codes = morton_from_keys(keys_from_points(ends, resolution_m=self.resolution_m))
        sample_codes = sample_codes[sample_codes != end_codes[ray]]
        return np.unique(sample_codes)

    def integrate(self, *, hit_keys: np.ndarray, hit_counts: np.ndarray, free_codes: np.ndarray,
                  endpoint_keys: np.ndarray | None = None) -> None:
        """One scan: voxels in `hit_keys` get a hit, voxels in `free_codes` a miss unless they are hit or an
        endpoint of this scan (OctoMap: occupied wins over free; each voxel updated once per scan)."""
        m = self.model
        hit_codes = morton_from_keys(hit_keys) if len(hit_keys) else np.zeros(0, np.uint64)
        order = np.argsort(hit_codes)
        hit_codes, hit_counts = hit_codes[order], np.asarray(hit_counts).reshape(-1, self.n_classes)[order]
        keep_out = hit_codes
        if endpoint_keys is not None and len(endpoint_keys):
            keep_out = np.union1d(hit_codes, morton_from_keys(endpoint_keys))
        free = np.setdiff1d(np.asarray(free_codes, dtype=np.uint64), keep_out, assume_unique=False)
        new = np.union1d(self.codes, np.union1d(hit_codes, free))
        lo = np.zeros(len(new), np.float32)
        cc = np.zeros((len(new), self.n_classes), np.int64)
        at = np.searchsorted(new, self.codes)
        lo[at] = self.log_odds
        cc[at] = self.class_counts
        lo[np.searchsorted(new, free)] += np.float32(m.miss)
        hit_at = np.searchsorted(new, hit_codes)
        lo[hit_at] += np.float32(m.hit)
        cc[hit_at] += hit_counts
        np.clip(lo, np.float32(logodds(m.clamp_min)), np.float32(logodds(m.clamp_max)), out=lo)
        self.codes, self.log_odds, self.class_counts = new, lo, cc

    def octree(self) -> Octree:
        occ = self.log_odds > np.float32(logodds(self.model.occupancy_threshold))
        cls = np.where(occ, voxel_class(self.class_counts), FREE_CLASS).astype(np.uint8)
        return Octree(resolution_m=self.resolution_m, codes=self.codes.copy(), occupied=occ,
                      counts=self.class_counts.sum(axis=1), class_ids=cls, log_odds=self.log_odds.copy())


# -- clearance and boxes ------------------------------------------------------------------------------------------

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
