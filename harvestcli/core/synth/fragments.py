"""Pixel ranges and fragments: the integer bookkeeping of the ray caster (`raster`) and the shadow map (`shading`).

A primitive's projected bounding box becomes an integer pixel range; a range is expanded row by row into
(primitive, row) pairs, each row is narrowed to the span its primitive can cover, and the spans are expanded into
flat (primitive, u, v) fragment arrays. Pixel centres are at integer coordinates (u right, v down).
"""

from __future__ import annotations

import numpy as np

from harvestcli.core.records import CameraIntrinsics


def pixel_ranges(umin, umax, vmin, vmax, *, width: int | None, height: int | None):
    """Float bounds → integer pixel ranges [u0, u1) x [v0, v1), clipped to the image when a size is given."""
    u0 = np.ceil(np.nan_to_num(umin, nan=1e9, posinf=1e9, neginf=-1e9)).astype(np.int64)
    u1 = np.floor(np.nan_to_num(umax, nan=-1e9, posinf=1e9, neginf=-1e9)).astype(np.int64) + 1
    v0 = np.ceil(np.nan_to_num(vmin, nan=1e9, posinf=1e9, neginf=-1e9)).astype(np.int64)
    v1 = np.floor(np.nan_to_num(vmax, nan=-1e9, posinf=1e9, neginf=-1e9)).astype(np.int64) + 1
    if width is not None:
        u0, u1 = np.clip(u0, 0, width), np.clip(u1, 0, width)
        v0, v1 = np.clip(v0, 0, height), np.clip(v1, 0, height)
    else:  # unclipped boxes are still capped so a degenerate one cannot explode
        u1 = np.minimum(u1, u0 + 20000)
        v1 = np.minimum(v1, v0 + 20000)
    return u0, u1, v0, v1


def expand_rows(v0, v1):
    """(primitive index, row v) for every row of each primitive's range [v0, v1)."""
    n = np.maximum(v1 - v0, 0)
    idx = np.repeat(np.arange(len(n)), n)
    return idx, np.arange(int(n.sum()), dtype=np.int64) + np.repeat(v0 - (np.cumsum(n) - n), n)


def expand_spans(idx, v, a, b):
    """All (idx, u, v) with a <= u < b on each span's row, in span order, u ascending."""
    n = np.maximum(b - a, 0)
    sp = np.repeat(np.arange(len(n)), n)
    return idx[sp], np.arange(int(n.sum()), dtype=np.int64) + (a - (np.cumsum(n) - n))[sp], v[sp]


def real_spans(qa, qh, qc, intr: CameraIntrinsics, *, inside_positive: bool):
    """Per row, the real u interval where qa·dx² + 2·qh·dx + qc is >= 0 (inside_positive, qa < 0) or <= 0
    (qa > 0), dx = (u - cx) / fx; an empty row gives the vertex twice (a tangent row keeps its pixel)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = qh * qh - qa * qc
        vertex = -qh / qa
        sq = np.sqrt(np.maximum(disc, 0.0)) / np.abs(qa)
    lo, hi = vertex - sq, vertex + sq
    return intr.cx + intr.fx * lo, intr.cx + intr.fx * hi


def int_spans(lo, hi, u0, u1, *, pad: int):
    """Integer [a, b) covering the real interval [lo, hi] widened by `pad` pixels, within [u0, u1)."""
    a = np.floor(np.nan_to_num(lo, nan=1e9, posinf=1e9, neginf=-1e9)).astype(np.int64) - pad
    b = np.ceil(np.nan_to_num(hi, nan=-1e9, posinf=1e9, neginf=-1e9)).astype(np.int64) + pad + 1
    return np.maximum(a, u0), np.minimum(b, u1)


def circle_row_spans(c, dv2, r2, u0, u1):
    """Per row, the integer span [a, b) of u in [u0, u1) with (u - c)**2 + dv2 <= r2, exactly as that test rounds:
    the test grows with |u - c| (so the pixels that pass are one run), the run's ends are the real roots rounded
    inwards, checked, and searched among the neighbours where the check fails (rare)."""
    def test(u):
        return (u - c) ** 2 + dv2 <= r2

    half = np.sqrt(np.maximum(r2 - dv2, 0.0))
    a = np.ceil(c - half).astype(np.int64)
    b = np.floor(c + half).astype(np.int64)
    live = r2 >= dv2  # otherwise no pixel passes, whatever the rounding: the test's sum is >= dv2 > r2
    bad = np.flatnonzero(live & ~(test(a) & ~test(a - 1) & test(b) & ~test(b + 1)))
    if len(bad):
        cb, dvb, rb = c[bad], dv2[bad], r2[bad]
        lo, hi = np.full(len(bad), np.int64(1 << 40)), np.full(len(bad), -np.int64(1 << 40))
        for k in range(3, -4, -1):  # the smallest passing pixel wins
            u = a[bad] + k
            lo = np.where((u - cb) ** 2 + dvb <= rb, u, lo)
        for k in range(-3, 4):  # the largest passing pixel wins
            u = b[bad] + k
            hi = np.where((u - cb) ** 2 + dvb <= rb, u, hi)
        a[bad], b[bad] = lo, hi
    b = np.where(live, b, a - 1)
    return np.maximum(a, u0), np.minimum(b + 1, u1)

