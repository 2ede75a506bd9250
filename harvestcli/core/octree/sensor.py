"""OctoMap's probabilistic sensor model: log-odds fusion of scans with free space from cast rays.

`LogOddsMap` is OctoMap's `insertPointCloud` on sorted Morton codes: hit 0.7, miss 0.4, clamping 0.12/0.97,
threshold 0.5, one update per voxel per scan, occupied winning over free within a scan, free space from rays
sampled every resolution/2. `octree()` gives the fused `tree.Octree` (free leaves included).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from harvestcli.core.octree.keys import keys_from_points, morton_from_keys
from harvestcli.core.octree.tree import CLASS_NAMES, FREE_CLASS, Octree, voxel_class


def logodds(p: float) -> float:
    return math.log(p / (1.0 - p))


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


__all__ = ["LogOddsMap", "SensorModel", "logodds"]
