"""Anchors fitted to the training boxes: k-means on (w, h) with the distance 1 - IoU (YOLOv2/v3)."""

from __future__ import annotations

import numpy as np


def wh_iou_np(wh: np.ndarray, centres: np.ndarray) -> np.ndarray:
    inter = np.minimum(wh[:, None, 0], centres[None, :, 0]) * np.minimum(wh[:, None, 1], centres[None, :, 1])
    union = (wh[:, 0] * wh[:, 1])[:, None] + (centres[:, 0] * centres[:, 1])[None, :] - inter
    return inter / np.maximum(union, 1e-12)


def kmeans_anchors(wh: np.ndarray, *, k: int = 6, seed: int = 0, iters: int = 300) -> np.ndarray:
    """k anchors (k, 2) from box sizes `wh` (N, 2) pixels, sorted by area ascending.

    Lloyd iterations with assignment by highest IoU and the median as each cluster's centre; k-means++-style
    seeding on 1 - IoU, deterministic for a seed.
    """
    wh = np.asarray(wh, dtype=np.float64).reshape(-1, 2)
    wh = wh[(wh > 0).all(1)]
    if len(wh) == 0:
        raise ValueError("no boxes to fit anchors to")
    rng = np.random.default_rng(seed)
    if len(wh) < k:
        wh = np.concatenate([wh] * (k // len(wh) + 1))
    centres = [wh[rng.integers(len(wh))]]
    for _ in range(1, k):
        d = 1 - wh_iou_np(wh, np.array(centres)).max(1)
        prob = d ** 2
        total = prob.sum()
        centres.append(wh[rng.choice(len(wh), p=prob / total)] if total > 0 else wh[rng.integers(len(wh))])
    c = np.array(centres)
    for _ in range(iters):
        near = wh_iou_np(wh, c).argmax(1)
        new = np.array([np.median(wh[near == j], axis=0) if (near == j).any() else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    return c[np.argsort(c[:, 0] * c[:, 1], kind="stable")]


def anchors_per_level(anchors: np.ndarray, *, levels: int = 3) -> list[list[list[float]]]:
    """Sorted anchors (levels * n, 2) -> [[w, h] x n] per level, smallest on the finest level (stride 8)."""
    a = np.asarray(anchors, dtype=np.float64)
    n = len(a) // levels
    return [[[round(float(w), 2), round(float(h), 2)] for w, h in a[i * n:(i + 1) * n]] for i in range(levels)]


def mean_best_iou(wh: np.ndarray, anchors: np.ndarray) -> float:
    """How well anchors fit: mean over boxes of the best anchor IoU."""
    return float(wh_iou_np(np.asarray(wh, dtype=np.float64).reshape(-1, 2), np.asarray(anchors).reshape(-1, 2))
                 .max(1).mean())
