"""Detection on frames larger than the network wants: cut into overlapping tile x tile windows, detect on each,
merge back with class-aware NMS (`PredictConfig(tile=...)`, `Detector.detect_tiled`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from harvestcli.core.records import Frame


@dataclass(frozen=True, eq=False)
class TiledFrame:
    """A frame in the batch stream that is detected whole by `Detector.detect_tiled`, not batched."""

    frame: Frame


def tile_windows(height: int, width: int, *, tile: int, overlap: float) -> list[tuple[int, int, int, int]]:
    """(x0, y0, x1, y1) windows of at most tile x tile covering the image, neighbours sharing at least
    `overlap` x tile pixels, evenly spread, row-major."""

    def starts(length: int) -> list[int]:
        if length <= tile:
            return [0]
        step = tile * (1.0 - overlap)
        n = int(math.ceil((length - tile) / step)) + 1
        return [int(round(v)) for v in np.linspace(0, length - tile, n)]

    return [(x, y, min(x + tile, width), min(y + tile, height)) for y in starts(height) for x in starts(width)]


def merge_tiles(dets: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], *,
                windows: Sequence[tuple[int, int, int, int]], size_hw: tuple[int, int], iou_thr: float,
                max_det: int, edge_px: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tile detections → image detections: shift each tile's boxes by its origin, drop boxes cut by a tile edge
    that lies inside the image (a neighbouring tile sees that object whole), then class-aware NMS over all."""
    import torch

    from harvestcli.core.nn.postprocess import batched_nms

    h, w = size_hw
    boxes, scores, cats = [], [], []
    for (b, s, c), (x0, y0, x1, y1) in zip(dets, windows):
        b = b + np.array([x0, y0, x0, y0], np.float32)
        cut = np.zeros(len(b), bool)
        if x0 > 0:
            cut |= b[:, 0] <= x0 + edge_px
        if y0 > 0:
            cut |= b[:, 1] <= y0 + edge_px
        if x1 < w:
            cut |= b[:, 2] >= x1 - edge_px
        if y1 < h:
            cut |= b[:, 3] >= y1 - edge_px
        boxes.append(b[~cut])
        scores.append(s[~cut])
        cats.append(c[~cut])
    b, s, c = np.concatenate(boxes), np.concatenate(scores), np.concatenate(cats)
    if not len(b):
        return b.reshape(0, 4).astype(np.float32), s.astype(np.float32), c.astype(np.int64)
    keep = batched_nms(torch.from_numpy(b), torch.from_numpy(s), torch.from_numpy(c), iou_thr=iou_thr)[:max_det]
    keep = keep.numpy()
    return b[keep], s[keep], c[keep]



__all__ = ["TiledFrame", "merge_tiles", "tile_windows"]
