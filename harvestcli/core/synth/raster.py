"""The z-buffer: the exact nearest depth and primitive id of every pixel of a synthetic view.

Every primitive is intersected with the rays of the pixels it can cover (`primitives`): the fragments of all
primitives of one kind are one flat array (`fragments`), each fragment's exact intersection depth is computed at
once, and the nearest fragment per pixel wins (`np.minimum.at`). The winning depth is exact: a pixel's 3D point is
`z * ((u - cx) / fx, (v - cy) / fy, 1)`. The ground and the background row lie behind everything.

Primitive ids: spheres 0..S-1 (apples first, apple i has id i), leaves S..S+M-1, cones after them; SKY, GROUND and
ROW (the background row) are negative.
"""

from __future__ import annotations

import numpy as np

from harvestcli.core.records import CameraIntrinsics
from harvestcli.core.synth.fragments import expand_rows, expand_spans, int_spans, pixel_ranges
from harvestcli.core.synth.primitives import (
    cone_fragments,
    disc_bounds,
    hit_cones,
    hit_discs,
    hit_spheres,
    leaf_row_spans,
    sphere_bounds,
    sphere_row_spans,
)
from harvestcli.core.synth.scene import Scene

SKY, GROUND, ROW = -1, -2, -3


def rasterize(scene: Scene, intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact nearest depth and primitive id per pixel, and each apple's unclipped projected-disc pixel count."""
    W, H = intr.width, intr.height
    S, D, C = scene.spheres, scene.discs, scene.cones
    n_s, n_d = len(S.radius), len(D.a)
    pix_parts, z_parts, id_parts = [], [], []

    def add(idx, u, v, t, offset):
        keep = np.isfinite(t)
        pix_parts.append(v[keep] * W + u[keep])
        z_parts.append(t[keep])
        id_parts.append(idx[keep] + offset)

    if n_s:
        u0, u1, v0, v1 = pixel_ranges(*sphere_bounds(S.center, S.radius, intr), width=W, height=H)
        si, rows = expand_rows(v0, v1)
        s0, s1 = int_spans(*sphere_row_spans(S.center, S.radius, si, rows, intr), u0[si], u1[si], pad=1)
        idx, u, v = expand_spans(si, rows, s0, s1)
        add(idx, u, v, hit_spheres(S.center, S.radius, idx, u, v, intr), 0)
    if n_d:
        u0, u1, v0, v1 = pixel_ranges(*disc_bounds(D.center, D.axis, D.normal, D.a, D.b, intr), width=W, height=H)
        li, rows = expand_rows(v0, v1)
        s0, s1 = leaf_row_spans(D.center, D.axis, D.normal, D.a, D.b, li, rows, intr, u0, u1)
        idx, u, v = expand_spans(li, rows, s0, s1)
        add(idx, u, v, hit_discs(D.center, D.axis, D.normal, D.a, D.b, idx, u, v, intr), n_s)
    if len(C.length):
        idx, u, v = cone_fragments(C.start, C.axis, C.length, C.r0, C.r1, intr, width=W, height=H)
        add(idx, u, v, hit_cones(C.start, C.axis, C.length, C.r0, C.r1, idx, u, v, intr), n_s + n_d)

    zbuf = np.full(H * W, np.inf)
    ids = np.full(H * W, SKY, dtype=np.int32)
    if pix_parts:
        pix, z, gid = np.concatenate(pix_parts), np.concatenate(z_parts), np.concatenate(id_parts)
        np.minimum.at(zbuf, pix, z)
        win = z == zbuf[pix]
        ids[pix[win]] = gid[win]
    zbuf = zbuf.reshape(H, W)
    ids = ids.reshape(H, W)

    # ground (y = ground_y) and the background row (a plane z = row_z below its ragged top), behind everything
    dy = ((np.arange(H) - intr.cy) / intr.fy)[:, None]  # (H, 1): the ground depends on the row only
    with np.errstate(divide="ignore"):
        zg = np.where(dy > 1e-6, scene.ground_y / dy, np.inf)
    top_rng = np.random.Generator(np.random.PCG64(scene.extra["noise_seed"] + 1))
    coarse = np.interp(np.arange(W), np.linspace(0, W - 1, 6), top_rng.normal(size=6))
    fine = np.interp(np.arange(W), np.linspace(0, W - 1, 24), top_rng.normal(size=24))
    top = scene.row_top_y + (0.3 * coarse + 0.06 * fine) * scene.row_z / 4.0
    row_hit = (dy * scene.row_z >= top[None, :]) & (scene.row_z < zg)
    zr = np.where(row_hit, scene.row_z, np.inf)
    zbg = np.minimum(zg, zr)
    bg_id = np.where(zr < zg, np.int32(ROW), np.where(np.isfinite(zg), np.int32(GROUND), np.int32(SKY)))
    behind = zbg < zbuf
    zbuf = np.where(behind, zbg, zbuf)
    ids = np.where(behind, bg_id, ids)

    disc_pixels = np.zeros(scene.n_apples, dtype=np.int64)
    if scene.n_apples:
        na = scene.n_apples
        c, r = S.center[:na], S.radius[:na]
        disc_pixels = _disc_pixel_counts(c, r, intr)
    return zbuf, ids, disc_pixels


def _disc_pixel_counts(center, radius, intr: CameraIntrinsics) -> np.ndarray:
    """Pixel centres whose ray meets each sphere, on the unbounded image plane, row by row: the pixels two or more
    inside a row's exact interval count without a test, the three at each end are tested like the z-buffer's."""
    u0, u1, v0, v1 = pixel_ranges(*sphere_bounds(center, radius, intr), width=None, height=None)
    si, rows = expand_rows(v0, v1)
    lo, hi = sphere_row_spans(center, radius, si, rows, intr)
    a = np.floor(np.nan_to_num(lo, nan=0.0)).astype(np.int64)
    b = np.ceil(np.nan_to_num(hi, nan=0.0)).astype(np.int64)
    lo_u, hi_u = u0[si], u1[si] - 1
    inner = np.maximum(np.minimum(b - 2, hi_u) - np.maximum(a + 2, lo_u) + 1, 0)
    cand = np.concatenate([a[:, None] + np.arange(-1, 2), b[:, None] + np.arange(-1, 2)], axis=1)  # (rows, 6)
    ok = (cand >= lo_u[:, None]) & (cand <= hi_u[:, None])
    ok[:, 3:] &= cand[:, 3:] > (a + 1)[:, None]  # the two ends overlap on a short row: test each pixel once
    ri, col = np.nonzero(ok)
    t = hit_spheres(center, radius, si[ri], cand[ri, col], rows[ri], intr)
    hits = np.bincount(si[ri[np.isfinite(t)]], minlength=len(radius))
    return (hits + np.bincount(si, weights=inner, minlength=len(radius)).astype(np.int64)).astype(np.int64)

