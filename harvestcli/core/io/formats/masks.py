"""Instance masks for the label formats: a record's mask, its tight box, 1-bit PNGs (LabelMe), and exact
mask <-> polygon conversion (YOLO, CVAT).

Polygons here follow the continuous pixel convention of COCO: pixel (row r, column c) covers the square
[c, c+1) x [r, r+1), so its centre is (c + 0.5, r + 0.5). `polygon_from_mask` traces the pixel *edges* of a
mask and `mask_from_polygons` samples pixel centres with the even-odd rule, which makes the pair exact:
`mask_from_polygons(polygon_from_mask(m)) == m` for every mask, holes and several pieces included.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np

from harvestcli.core.errors import InputError
from harvestcli.core.records import Annotation

# -- masks --------------------------------------------------------------------------------------------------------

def mask_of(ann: Annotation) -> np.ndarray | None:
    if ann.rle is None:
        return None
    from harvestcli.core.io.formats.coco import mask_from_rle

    return mask_from_rle(dict(ann.rle))


def bbox_of_mask(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Tight pixel box (x0, y0, x1, y1) inclusive of a mask, or None when empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def xywh_of_mask(mask: np.ndarray) -> tuple[float, float, float, float]:
    b = bbox_of_mask(mask)
    if b is None:
        return 0.0, 0.0, 0.0, 0.0
    return float(b[0]), float(b[1]), float(b[2] - b[0] + 1), float(b[3] - b[1] + 1)


def png_bytes_from_mask(mask: np.ndarray) -> bytes:
    """A bool/0-1 mask as a 1-bit PNG (what LabelMe writes)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(mask, dtype=bool)).save(buf, format="PNG")
    return buf.getvalue()


def mask_from_png_bytes(data: bytes, *, source: object) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()
            arr = np.asarray(img)
    except (UnidentifiedImageError, OSError, ValueError) as err:
        raise InputError(source, f"mask is not a readable PNG ({err})") from None
    if arr.ndim == 3:
        arr = arr[..., 0] if arr.shape[2] < 4 else arr[..., 3]
    return arr > 0


# -- polygons -----------------------------------------------------------------------------------------------------

def _loops_from_mask(mask: np.ndarray) -> list[np.ndarray]:
    """Closed loops of the pixel-edge boundary, each an (N, 2) int array of corner (x, y) points."""
    m = np.pad(np.asarray(mask, dtype=bool), 1)
    # Directed unit edges with the region on the right (screen coordinates, y down), in padded indices.
    edges: dict[tuple[int, int], list[tuple[int, int]]] = {}
    inside = m[1:-1, 1:-1]

    def add(sel: np.ndarray, start: tuple[int, int], end: tuple[int, int]) -> None:
        rr, cc = np.nonzero(sel)
        for r, c in zip(rr.tolist(), cc.tolist()):
            a = (c + start[0], r + start[1])
            b = (c + end[0], r + end[1])
            edges.setdefault(a, []).append(b)

    add(inside & ~m[:-2, 1:-1], (0, 0), (1, 0))    # top side: left → right
    add(inside & ~m[1:-1, 2:], (1, 0), (1, 1))     # right side: down
    add(inside & ~m[2:, 1:-1], (1, 1), (0, 1))     # bottom side: right → left
    add(inside & ~m[1:-1, :-2], (0, 1), (0, 0))    # left side: up
    loops = []
    for start in sorted(edges):
        while edges.get(start):
            pts = [start]
            cur = start
            prev_dir = None
            while True:
                outs = edges[cur]
                if len(outs) > 1 and prev_dir is not None:
                    # At a pinch (two pixels touching corner to corner) turn right: keeps pieces apart.
                    right = (-prev_dir[1], prev_dir[0])
                    pick = next((o for o in outs if (o[0] - cur[0], o[1] - cur[1]) == right), outs[0])
                    outs.remove(pick)
                    nxt = pick
                else:
                    nxt = outs.pop()
                prev_dir = (nxt[0] - cur[0], nxt[1] - cur[1])
                cur = nxt
                if cur == start:
                    break
                pts.append(cur)
            arr = np.asarray(pts, dtype=np.int64)
            # keep corners only
            prev = np.roll(arr, 1, axis=0)
            nxt = np.roll(arr, -1, axis=0)
            d1 = arr - prev
            d2 = nxt - arr
            corner = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) != 0
            loops.append(arr[corner])
    return loops


def polygon_from_mask(mask: np.ndarray) -> np.ndarray:
    """One polygon (N, 2) float (x, y) tracing a mask's pixel edges; several pieces and holes are joined by
    zero-width axis-aligned bridges (there and back), so even-odd filling reproduces the mask exactly.
    Empty mask → shape (0, 2)."""
    b = bbox_of_mask(np.asarray(mask, dtype=bool))
    if b is None:
        return np.zeros((0, 2), dtype=np.float64)
    x0, y0, x1, y1 = b
    offset = np.array([x0, y0], dtype=np.int64)
    loops = [loop + offset for loop in _loops_from_mask(np.asarray(mask, dtype=bool)[y0:y1 + 1, x0:x1 + 1])]
    if not loops:
        return np.zeros((0, 2), dtype=np.float64)
    first = loops[0]
    anchor = first[0]
    pts = [first, anchor[None, :]]
    for loop in loops[1:]:
        p = loop[0]
        elbow = np.array([[p[0], anchor[1]]])
        pts += [elbow, loop, p[None, :], elbow, anchor[None, :]]
    poly = np.concatenate(pts, axis=0).astype(np.float64)
    # drop consecutive duplicates (the closing point equals the first)
    keep = np.ones(len(poly), dtype=bool)
    keep[1:] = np.any(poly[1:] != poly[:-1], axis=1)
    poly = poly[keep]
    if len(poly) > 1 and np.array_equal(poly[0], poly[-1]):
        poly = poly[:-1]
    return poly


def mask_from_polygons(polygons: Sequence[np.ndarray], *, height: int, width: int) -> np.ndarray:
    """Even-odd fill of closed polygons (each (N, 2) x, y in continuous pixel coordinates) sampled at pixel
    centres; several polygons are combined by the same even-odd rule."""
    rows_list, xs_list = [], []
    for poly in polygons:
        p = np.asarray(poly, dtype=np.float64).reshape(-1, 2)
        if len(p) < 3:
            continue
        a = p
        b = np.roll(p, -1, axis=0)
        y0 = np.minimum(a[:, 1], b[:, 1])
        y1 = np.maximum(a[:, 1], b[:, 1])
        nonflat = y1 > y0
        a, b, y0, y1 = a[nonflat], b[nonflat], y0[nonflat], y1[nonflat]
        # rows r whose centre r + 0.5 lies in [y0, y1)
        r0 = np.clip(np.ceil(y0 - 0.5), 0, height).astype(np.int64)
        r1 = np.clip(np.ceil(y1 - 0.5), 0, height).astype(np.int64)
        counts = r1 - r0
        if counts.sum() == 0:
            continue
        idx = np.repeat(np.arange(len(a)), counts)
        rows = np.concatenate([np.arange(s, e) for s, e in zip(r0.tolist(), r1.tolist()) if e > s])
        yc = rows + 0.5
        ax, ay, bx, by = a[idx, 0], a[idx, 1], b[idx, 0], b[idx, 1]
        xs = ax + (yc - ay) * (bx - ax) / (by - ay)
        rows_list.append(rows)
        xs_list.append(xs)
    out = np.zeros((height, width), dtype=bool)
    if not rows_list:
        return out
    rows = np.concatenate(rows_list)
    xs = np.concatenate(xs_list)
    cols = np.clip(np.ceil(xs - 0.5), 0, width).astype(np.int64)
    # work inside the rows and columns the crossings span
    r0, r1 = int(rows.min()), int(rows.max()) + 1
    c0, c1 = int(cols.min()), int(cols.max()) + 1
    toggles = np.zeros((r1 - r0, c1 - c0 + 1), dtype=np.int32)
    np.add.at(toggles, (rows - r0, cols - c0), 1)
    inside = (np.cumsum(toggles, axis=1)[:, : c1 - c0] & 1).astype(bool)
    c_end = min(c1, width)
    out[r0:r1, c0:c_end] = inside[:, : c_end - c0]
    return out
