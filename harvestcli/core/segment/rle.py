"""Instance masks to COCO compressed RLE, fast for masks that cover a few columns of a large image (what the
segment writer stores and the model labeller reports)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def rles_from_masks(masks: np.ndarray, *, regions: Sequence[tuple[int, int, int, int] | None] | None = None,
                    ) -> list[dict[str, Any]]:
    """Full-image masks (N, H, W) -> COCO compressed RLEs, identical to `coco.rle_from_mask` of each mask, faster
    for masks that cover a few columns: the runs are found in the stripe of columns the mask touches, the empty
    columns either side are added as counts, and pycocotools compresses the counts. `regions`: per mask an
    (x0, y0, x1, y1) outside of which it is all False, or None for an empty mask (what `paste_masks_into` returns),
    so the stripe is found without reading the whole image."""
    from pycocotools import mask as mask_utils

    out = []
    n, h, w = masks.shape
    for i, m in enumerate(masks):
        if regions is None:
            cols = np.flatnonzero(m.any(0))
        elif regions[i] is None:
            cols = np.zeros(0, np.int64)
        else:
            rx0, ry0, rx1, ry1 = regions[i]
            cols = rx0 + np.flatnonzero(m[ry0:ry1, rx0:rx1].any(0))
        x0, x1 = (int(cols[0]), int(cols[-1]) + 1) if len(cols) else (0, 0)
        v = np.ascontiguousarray(m[:, x0:x1].T).ravel()  # the stripe's pixels, column-major
        if len(v):
            change = np.flatnonzero(v[1:] != v[:-1]) + 1
            counts = ([0] if v[0] else []) + np.diff(np.concatenate([[0], change, [len(v)]])).tolist()
        else:
            counts = [0]
        counts[0] += x0 * h
        tail = (w - x1) * h
        if tail:
            if len(counts) % 2:  # the last run is zeros
                counts[-1] += tail
            else:
                counts.append(tail)
        rle = mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)
        out.append({"size": [h, w], "counts": rle["counts"].decode("ascii")})
    return out



__all__ = ["rles_from_masks"]
