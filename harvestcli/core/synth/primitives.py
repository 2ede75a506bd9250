"""The synthetic scene's primitives seen from a pinhole camera: spheres (apples, joints), leaves (tapered ellipses)
and cones (branches, trunk, stems). For each kind: its image-plane bounds, the pixel spans of each row its rays can
meet, and the exact depth z of each fragment's ray on it (inf where the ray misses).

A pixel's ray is d = ((u - cx) / fx, (v - cy) / fy, 1), so a depth z along the optical axis is the point z·d.
"""

from __future__ import annotations

import numpy as np

from harvestcli.core.records import CameraIntrinsics
from harvestcli.core.synth.fragments import expand_rows, expand_spans, int_spans, pixel_ranges, real_spans

# -- spheres ----------------------------------------------------------------------------------------------------------

def _rays(u, v, intr: CameraIntrinsics):
    return (u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy


def sphere_bounds(center: np.ndarray, radius: np.ndarray, intr: CameraIntrinsics):
    """Exact image-plane extents (umin, umax, vmin, vmax) of spheres in front of the camera (NaN otherwise)."""
    x, y, z = center[:, 0], center[:, 1], center[:, 2]
    out = []
    for lateral, f, c in ((x, intr.fx, intr.cx), (y, intr.fy, intr.cy)):
        rho = np.hypot(lateral, z)
        with np.errstate(invalid="ignore", divide="ignore"):
            beta = np.arcsin(np.clip(radius / rho, 0.0, 1.0))
        alpha = np.arctan2(lateral, z)
        lo = np.clip(alpha - beta, -1.5, 1.5)
        hi = np.clip(alpha + beta, -1.5, 1.5)
        out += [c + f * np.tan(lo), c + f * np.tan(hi)]
    bad = (z - radius) <= 0.01
    for a in out:
        a[bad] = np.nan
    return out[0], out[1], out[2], out[3]


def sphere_row_spans(center, radius, idx, v, intr: CameraIntrinsics):
    """Per (sphere, row v): the real u interval of the rays that meet the sphere (spheres in front of the camera)."""
    c = center[idx]
    dy = (v - intr.cy) / intr.fy
    cc = np.einsum("ij,ij->i", c, c) - radius[idx] ** 2
    B = dy * c[:, 1] + c[:, 2]
    # (dx·c0 + B)² - (dx² + dy² + 1)·cc >= 0; the dx² coefficient r² - c1² - c2² is negative in front
    return real_spans(c[:, 0] * c[:, 0] - cc, c[:, 0] * B, B * B - (dy * dy + 1.0) * cc, intr, inside_positive=True)


def hit_spheres(center, radius, idx, u, v, intr: CameraIntrinsics):
    """Depth z of each fragment's ray on its sphere (near intersection), inf where it misses."""
    dx, dy = _rays(u, v, intr)
    c = center[idx]
    b = dx * c[:, 0] + dy * c[:, 1] + c[:, 2]
    dd = dx * dx + dy * dy + 1.0
    cc = np.einsum("ij,ij->i", c, c) - radius[idx] ** 2
    disc = b * b - dd * cc
    ok = disc >= 0
    t = np.full(len(idx), np.inf)
    t[ok] = (b[ok] - np.sqrt(disc[ok])) / dd[ok]
    t[t <= 0] = np.inf
    return t



# -- leaves -----------------------------------------------------------------------------------------------------------

def disc_bounds(center, axis, normal, a, b, intr: CameraIntrinsics):
    e2 = np.cross(normal, axis)
    corners = np.stack([center + sa * a[:, None] * axis + sb * b[:, None] * e2
                        for sa in (-1, 1) for sb in (-1, 1)], axis=1)  # (M, 4, 3)
    z = corners[..., 2]
    bad = np.any(z <= 0.02, axis=1)
    zs = np.where(z > 0.02, z, 1.0)
    uu = intr.cx + intr.fx * corners[..., 0] / zs
    vv = intr.cy + intr.fy * corners[..., 1] / zs
    umin, umax, vmin, vmax = uu.min(1), uu.max(1), vv.min(1), vv.max(1)
    for arr in (umin, umax, vmin, vmax):
        arr[bad] = np.nan
    return umin, umax, vmin, vmax


def leaf_row_spans(center, axis, normal, a, b, idx, v, intr: CameraIntrinsics, u0, u1):
    """Per (leaf, row v): integer u spans holding every pixel whose ray meets the leaf's ellipse s1² + s2² <= 1
    (the tapered leaf lies inside it), padded by a pixel; the whole box row where the conic is ill-conditioned."""
    e2 = np.cross(normal, axis)
    e1a, e2b = axis / a[:, None], e2 / b[:, None]
    nc = np.einsum("ij,ij->i", normal, center)
    c1, c2 = np.einsum("ij,ij->i", e1a, center), np.einsum("ij,ij->i", e2b, center)
    n, f1, f2, k0, k1, k2 = normal[idx], e1a[idx], e2b[idx], nc[idx], c1[idx], c2[idx]
    dy = (v - intr.cy) / intr.fy
    # s_i = N_i / D with D = n·d and N_i = (n·c)(f_i·d) - (c·f_i)(n·d), d = (dx, dy, 1): linear in dx per row
    a3, b3 = n[:, 0], n[:, 1] * dy + n[:, 2]
    a1, b1 = k0 * f1[:, 0] - k1 * a3, k0 * (f1[:, 1] * dy + f1[:, 2]) - k1 * b3
    a2, b2 = k0 * f2[:, 0] - k2 * a3, k0 * (f2[:, 1] * dy + f2[:, 2]) - k2 * b3
    qa = a1 * a1 + a2 * a2 - a3 * a3
    lo, hi = real_spans(qa, a1 * b1 + a2 * b2 - a3 * b3, b1 * b1 + b2 * b2 - b3 * b3, intr, inside_positive=False)
    s0, s1 = int_spans(lo, hi, u0[idx], u1[idx], pad=1)
    weak = ~(qa > 1e-9 * (a1 * a1 + a2 * a2 + a3 * a3)) | ~np.isfinite(lo) | ~np.isfinite(hi)
    s0[weak], s1[weak] = u0[idx][weak], u1[idx][weak]
    return s0, s1


def leaf_coords(center, axis, normal, a, b, idx, px, py, pz):
    """Leaf-plane coordinates (s1 along the major axis, s2 across), both scaled to the semi-axes."""
    e2 = np.cross(normal, axis)
    col = [np.ascontiguousarray(m[:, j]) for m in (center, axis, e2) for j in range(3)]
    qx, qy, qz = px - col[0][idx], py - col[1][idx], pz - col[2][idx]
    s1 = (qx * col[3][idx] + qy * col[4][idx] + qz * col[5][idx]) / a[idx]
    s2 = (qx * col[6][idx] + qy * col[7][idx] + qz * col[8][idx]) / b[idx]
    return s1, s2


def _leaf_inside(s1, s2):
    # an ellipse narrowed towards the tip (s1 > 0): a leaf, not a coin
    taper = 1.0 - 0.45 * np.clip(s1, 0.0, 1.0) ** 2
    return s1 * s1 + (s2 / taper) ** 2 <= 1.0


def _leaf_params(center, axis, normal, a, b) -> np.ndarray:
    """Per leaf, packed for one gather per fragment: n (3), n.c, e1/a (3), c.e1/a, e2/b (3), c.e2/b; float32."""
    e2 = np.cross(normal, axis)
    e1a = axis / a[:, None]
    e2b = e2 / b[:, None]
    return np.column_stack([
        normal, np.einsum("ij,ij->i", normal, center), e1a, np.einsum("ij,ij->i", e1a, center),
        e2b, np.einsum("ij,ij->i", e2b, center),
    ]).astype(np.float32)


def hit_discs(center, axis, normal, a, b, idx, u, v, intr: CameraIntrinsics):
    """Depth of each fragment's ray on its leaf, inf where it misses (float32 arithmetic, float64 result)."""
    pT = np.ascontiguousarray(_leaf_params(center, axis, normal, a, b).T)
    p = [col[idx] for col in pT]  # per fragment: 12 gathers from small contiguous columns
    dx = ((u - intr.cx) / intr.fx).astype(np.float32)
    dy = ((v - intr.cy) / intr.fy).astype(np.float32)
    denom = p[0] * dx + p[1] * dy + p[2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = p[3] / denom
        s1 = t * (p[4] * dx + p[5] * dy + p[6]) - p[7]
        s2 = t * (p[8] * dx + p[9] * dy + p[10]) - p[11]
        inside = (t > 0) & (np.abs(denom) > 1e-6) & _leaf_inside(s1, s2)
    out = np.full(len(idx), np.inf)
    out[inside] = t[inside]
    return out



# -- cones ------------------------------------------------------------------------------------------------------------

def _cone_bounds(start, axis, length, r0, r1, intr: CameraIntrinsics):
    end = start + axis * length[:, None]
    b0 = sphere_bounds(start, r0, intr)
    b1 = sphere_bounds(end, r1, intr)
    return (np.minimum(b0[0], b1[0]), np.maximum(b0[1], b1[1]), np.minimum(b0[2], b1[2]), np.maximum(b0[3], b1[3]))


def _cone_piece_ranges(start, axis, length, r0, r1, intr: CameraIntrinsics, *, width: int, height: int):
    """Pixel ranges of each cone cut into pieces about 1.5 radii long (a thin slanted branch fills little of its
    whole box): (cone index, u0, u1, v0, v1) per piece, each within the whole cone's range."""
    whole = pixel_ranges(*_cone_bounds(start, axis, length, r0, r1, intr), width=width, height=height)
    n_p = np.clip(np.ceil(length / (1.5 * np.maximum(np.maximum(r0, r1), 1e-4))), 1, 12).astype(np.int64)
    ci = np.repeat(np.arange(len(length)), n_p)
    j = np.arange(len(ci)) - np.repeat(np.cumsum(n_p) - n_p, n_p)
    f0, f1 = j / n_p[ci], (j + 1) / n_p[ci]
    ends = []
    for f in (f0, f1):
        ends.append(sphere_bounds(start[ci] + axis[ci] * (f * length[ci])[:, None], r0[ci] + (r1[ci] - r0[ci]) * f,
                                  intr))
    b = (np.minimum(ends[0][0], ends[1][0]), np.maximum(ends[0][1], ends[1][1]),
         np.minimum(ends[0][2], ends[1][2]), np.maximum(ends[0][3], ends[1][3]))
    pu0, pu1, pv0, pv1 = pixel_ranges(*b, width=width, height=height)
    wu0, wu1, wv0, wv1 = (w[ci] for w in whole)
    return ci, np.maximum(pu0, wu0), np.minimum(pu1, wu1), np.maximum(pv0, wv0), np.minimum(pv1, wv1)


def cone_fragments(start, axis, length, r0, r1, intr: CameraIntrinsics, *, width: int, height: int):
    """(cone, u, v) fragments: per cone and row, the span of its pieces' ranges on that row (cone-major,
    row-major, u ascending, as a box expansion orders them)."""
    ci, u0, u1, v0, v1 = _cone_piece_ranges(start, axis, length, r0, r1, intr, width=width, height=height)
    keep = u1 > u0
    ci, u0, u1, v0, v1 = ci[keep], u0[keep], u1[keep], v0[keep], v1[keep]
    pi, rows = expand_rows(v0, v1)
    if len(pi) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    key = ci[pi] * height + rows
    order = np.argsort(key, kind="stable")
    key = key[order]
    first = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    a = np.minimum.reduceat(u0[pi][order], first)
    b = np.maximum.reduceat(u1[pi][order], first)
    return expand_spans(key[first] // height, key[first] % height, a, b)


def hit_cones(start, axis, length, r0, r1, idx, u, v, intr: CameraIntrinsics):
    """Near intersection of each ray with its tapered cylinder's side (caps are covered by the joint spheres)."""
    dx, dy = _rays(u, v, intr)
    # per cone first, then gathered per fragment (the same arithmetic as per fragment, done once per cone)
    k_c = (r1 - r0) / length
    as_c = np.einsum("ij,ij->i", start, axis)
    ap_c = start - as_c[:, None] * axis
    alpha_c = r0 - k_c * as_c
    qc_c = np.einsum("ij,ij->i", ap_c, ap_c) - alpha_c * alpha_c
    w0, w1, w2 = axis[:, 0][idx], axis[:, 1][idx], axis[:, 2][idx]
    as_, alpha, qc, L, k = as_c[idx], alpha_c[idx], qc_c[idx], length[idx], k_c[idx]
    ds = dx * w0 + dy * w1 + w2
    dpx, dpy, dpz = dx - ds * w0, dy - ds * w1, 1.0 - ds * w2
    beta = k * ds
    qa = dpx * dpx + dpy * dpy + dpz * dpz - beta * beta
    qb = dpx * ap_c[:, 0][idx] + dpy * ap_c[:, 1][idx] + dpz * ap_c[:, 2][idx] + alpha * beta
    disc = qb * qb - qa * qc
    ok = (disc >= 0) & (qa > 1e-12)
    t = np.full(len(idx), np.inf)
    t[ok] = (qb[ok] - np.sqrt(disc[ok])) / qa[ok]
    s = t * ds - as_
    t[~((t > 0) & (s >= 0) & (s <= L))] = np.inf
    return t

