"""A vectorised z-buffer ray caster for the synthetic scenes (NumPy only, one core).

Every primitive is intersected with the rays of the pixels inside its projected bounding box: the boxes of all
primitives of one kind are expanded into one flat array of (primitive, pixel) fragments, each fragment's exact
intersection depth is computed at once, and the nearest fragment per pixel wins (`np.minimum.at`). The winning
depth is exact: a pixel's 3D point is `z * ((u - cx) / fx, (v - cy) / fy, 1)`. Shading is deferred: normals and
albedo are computed only for the visible pixel of each ray. Shadows come from a light-space map (an orthographic
view from the sun) into which every occluder is splatted as a disc.

Pixel centres are at integer coordinates (u right, v down). Primitive ids: spheres 0..S-1 (apples first, apple i has
id i), leaves S..S+M-1, cones after them; SKY, GROUND and ROW (the background row) are negative.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harvestcli.core.records import CameraIntrinsics

from harvestcli.core.synth.scene import CLASS_APPLE, CLASS_BACKGROUND, CLASS_BRANCH, Scene

SKY, GROUND, ROW = -1, -2, -3


@dataclass
class Rendered:
    """One rendered view. `z_true` is the exact depth along the optical axis (metres, inf where nothing is hit)."""

    color: np.ndarray  # (H, W, 3) uint8 RGB
    z_true: np.ndarray  # (H, W) float64; inf for sky
    prim: np.ndarray  # (H, W) int32 primitive id (negative: SKY, GROUND, ROW)
    semantic: np.ndarray  # (H, W) uint8: 0 background, 1 apple, 2 branch
    specular: np.ndarray  # (H, W) float32 specular term (for the depth sensor's dropouts)
    disc_pixels: np.ndarray  # (n_apples,) pixel centres inside each apple's projected disc, image border ignored


# -- fragments ------------------------------------------------------------------------------------------------------

def _pixel_ranges(umin, umax, vmin, vmax, *, width: int | None, height: int | None):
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


def _expand(u0, u1, v0, v1):
    """All (primitive index, u, v) in each primitive's pixel range, as flat arrays."""
    w = np.maximum(u1 - u0, 0)
    h = np.maximum(v1 - v0, 0)
    n = w * h
    total = int(n.sum())
    if total == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    idx = np.repeat(np.arange(len(n)), n)
    starts = np.cumsum(n) - n
    k = np.arange(total, dtype=np.int64) - starts[idx]
    wi = w[idx]
    return idx, u0[idx] + k % wi, v0[idx] + k // wi


def _expand_rows(v0, v1):
    """(primitive index, row v) for every row of each primitive's range [v0, v1)."""
    n = np.maximum(v1 - v0, 0)
    idx = np.repeat(np.arange(len(n)), n)
    return idx, np.arange(int(n.sum()), dtype=np.int64) + np.repeat(v0 - (np.cumsum(n) - n), n)


def _expand_spans(idx, v, a, b):
    """All (idx, u, v) with a <= u < b on each span's row, in span order, u ascending."""
    n = np.maximum(b - a, 0)
    sp = np.repeat(np.arange(len(n)), n)
    return idx[sp], np.arange(int(n.sum()), dtype=np.int64) + (a - (np.cumsum(n) - n))[sp], v[sp]


def _real_spans(qa, qh, qc, intr: CameraIntrinsics, *, inside_positive: bool):
    """Per row, the real u interval where qa·dx² + 2·qh·dx + qc is >= 0 (inside_positive, qa < 0) or <= 0
    (qa > 0), dx = (u - cx) / fx; an empty row gives the vertex twice (a tangent row keeps its pixel)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = qh * qh - qa * qc
        vertex = -qh / qa
        sq = np.sqrt(np.maximum(disc, 0.0)) / np.abs(qa)
    lo, hi = vertex - sq, vertex + sq
    return intr.cx + intr.fx * lo, intr.cx + intr.fx * hi


def _sphere_row_spans(center, radius, idx, v, intr: CameraIntrinsics):
    """Per (sphere, row v): the real u interval of the rays that meet the sphere (spheres in front of the camera)."""
    c = center[idx]
    dy = (v - intr.cy) / intr.fy
    cc = np.einsum("ij,ij->i", c, c) - radius[idx] ** 2
    B = dy * c[:, 1] + c[:, 2]
    # (dx·c0 + B)² - (dx² + dy² + 1)·cc >= 0; the dx² coefficient r² - c1² - c2² is negative in front
    return _real_spans(c[:, 0] * c[:, 0] - cc, c[:, 0] * B, B * B - (dy * dy + 1.0) * cc, intr, inside_positive=True)


def _int_spans(lo, hi, u0, u1, *, pad: int):
    """Integer [a, b) covering the real interval [lo, hi] widened by `pad` pixels, within [u0, u1)."""
    a = np.floor(np.nan_to_num(lo, nan=1e9, posinf=1e9, neginf=-1e9)).astype(np.int64) - pad
    b = np.ceil(np.nan_to_num(hi, nan=-1e9, posinf=1e9, neginf=-1e9)).astype(np.int64) + pad + 1
    return np.maximum(a, u0), np.minimum(b, u1)


def _leaf_row_spans(center, axis, normal, a, b, idx, v, intr: CameraIntrinsics, u0, u1):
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
    lo, hi = _real_spans(qa, a1 * b1 + a2 * b2 - a3 * b3, b1 * b1 + b2 * b2 - b3 * b3, intr, inside_positive=False)
    s0, s1 = _int_spans(lo, hi, u0[idx], u1[idx], pad=1)
    weak = ~(qa > 1e-9 * (a1 * a1 + a2 * a2 + a3 * a3)) | ~np.isfinite(lo) | ~np.isfinite(hi)
    s0[weak], s1[weak] = u0[idx][weak], u1[idx][weak]
    return s0, s1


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


def _disc_bounds(center, axis, normal, a, b, intr: CameraIntrinsics):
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


def _leaf_coords(center, axis, normal, a, b, idx, px, py, pz):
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


def _cone_bounds(start, axis, length, r0, r1, intr: CameraIntrinsics):
    end = start + axis * length[:, None]
    b0 = sphere_bounds(start, r0, intr)
    b1 = sphere_bounds(end, r1, intr)
    return (np.minimum(b0[0], b1[0]), np.maximum(b0[1], b1[1]), np.minimum(b0[2], b1[2]), np.maximum(b0[3], b1[3]))


def _cone_piece_ranges(start, axis, length, r0, r1, intr: CameraIntrinsics, *, width: int, height: int):
    """Pixel ranges of each cone cut into pieces about 1.5 radii long (a thin slanted branch fills little of its
    whole box): (cone index, u0, u1, v0, v1) per piece, each within the whole cone's range."""
    whole = _pixel_ranges(*_cone_bounds(start, axis, length, r0, r1, intr), width=width, height=height)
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
    pu0, pu1, pv0, pv1 = _pixel_ranges(*b, width=width, height=height)
    wu0, wu1, wv0, wv1 = (w[ci] for w in whole)
    return ci, np.maximum(pu0, wu0), np.minimum(pu1, wu1), np.maximum(pv0, wv0), np.minimum(pv1, wv1)


def _cone_fragments(start, axis, length, r0, r1, intr: CameraIntrinsics, *, width: int, height: int):
    """(cone, u, v) fragments: per cone and row, the span of its pieces' ranges on that row (cone-major,
    row-major, u ascending, as a box expansion orders them)."""
    ci, u0, u1, v0, v1 = _cone_piece_ranges(start, axis, length, r0, r1, intr, width=width, height=height)
    keep = u1 > u0
    ci, u0, u1, v0, v1 = ci[keep], u0[keep], u1[keep], v0[keep], v1[keep]
    pi, rows = _expand_rows(v0, v1)
    if len(pi) == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, e
    key = ci[pi] * height + rows
    order = np.argsort(key, kind="stable")
    key = key[order]
    first = np.flatnonzero(np.concatenate([[True], key[1:] != key[:-1]]))
    a = np.minimum.reduceat(u0[pi][order], first)
    b = np.maximum.reduceat(u1[pi][order], first)
    return _expand_spans(key[first] // height, key[first] % height, a, b)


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


# -- the z-buffer ---------------------------------------------------------------------------------------------------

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
        u0, u1, v0, v1 = _pixel_ranges(*sphere_bounds(S.center, S.radius, intr), width=W, height=H)
        si, rows = _expand_rows(v0, v1)
        s0, s1 = _int_spans(*_sphere_row_spans(S.center, S.radius, si, rows, intr), u0[si], u1[si], pad=1)
        idx, u, v = _expand_spans(si, rows, s0, s1)
        add(idx, u, v, hit_spheres(S.center, S.radius, idx, u, v, intr), 0)
    if n_d:
        u0, u1, v0, v1 = _pixel_ranges(*_disc_bounds(D.center, D.axis, D.normal, D.a, D.b, intr), width=W, height=H)
        li, rows = _expand_rows(v0, v1)
        s0, s1 = _leaf_row_spans(D.center, D.axis, D.normal, D.a, D.b, li, rows, intr, u0, u1)
        idx, u, v = _expand_spans(li, rows, s0, s1)
        add(idx, u, v, hit_discs(D.center, D.axis, D.normal, D.a, D.b, idx, u, v, intr), n_s)
    if len(C.length):
        idx, u, v = _cone_fragments(C.start, C.axis, C.length, C.r0, C.r1, intr, width=W, height=H)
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
    u0, u1, v0, v1 = _pixel_ranges(*sphere_bounds(center, radius, intr), width=None, height=None)
    si, rows = _expand_rows(v0, v1)
    lo, hi = _sphere_row_spans(center, radius, si, rows, intr)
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


# -- shading --------------------------------------------------------------------------------------------------------

def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _perp(v: np.ndarray) -> np.ndarray:
    helper = np.where(np.abs(v[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e = np.cross(v, helper)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    """Smooth noise in about [-1, 1]: random values on a coarse grid, bicubically upsampled."""
    import cv2

    coarse = rng.normal(size=(max(2, cells[0]), max(2, cells[1]))).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def _shadow(scene: Scene, points: np.ndarray, own: np.ndarray) -> np.ndarray:
    """1.0 where a point sees the sun, 0.0 where another primitive is between it and the sun."""
    if len(points) == 0:
        return np.ones(0)
    L = scene.sun
    e1 = np.cross(L, [0.0, 0.0, 1.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(L, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(L, e1)
    S, D, C = scene.spheres, scene.discs, scene.cones
    n_s, n_d = len(S.radius), len(D.a)
    occ_c = [S.center, D.center]
    occ_r = [S.radius, np.sqrt(D.a * D.b * np.maximum(np.abs(D.normal @ L), 0.3))]
    occ_id = [np.arange(n_s), n_s + np.arange(n_d)]
    if len(C.length):  # cones: discs every half radius along the axis
        steps = np.maximum(1, np.ceil(C.length / np.maximum(0.5 * np.maximum(C.r0, C.r1), 0.004))).astype(np.int64)
        ci = np.repeat(np.arange(len(C.length)), steps + 1)
        frac = (np.arange(len(ci)) - np.repeat(np.cumsum(steps + 1) - (steps + 1), steps + 1)) / np.repeat(steps, steps + 1)
        occ_c.append(C.start[ci] + C.axis[ci] * (frac * C.length[ci])[:, None])
        occ_r.append(C.r0[ci] + (C.r1[ci] - C.r0[ci]) * frac)
        occ_id.append(n_s + n_d + ci)
    oc, orad, oid = np.concatenate(occ_c), np.concatenate(occ_r), np.concatenate(occ_id)
    q1, q2, h = (oc @ np.column_stack([e1, e2, L])).T
    proj = points @ np.column_stack([e1, e2, L])  # one pass over the points
    p1, p2, ph = proj[:, 0], proj[:, 1], proj[:, 2]
    lo1, hi1, lo2, hi2 = p1.min() - 0.05, p1.max() + 0.05, p2.min() - 0.05, p2.max() + 0.05
    cell = max(0.004, (hi1 - lo1) / 480.0, (hi2 - lo2) / 480.0)
    gw, gh = int((hi1 - lo1) / cell) + 1, int((hi2 - lo2) / cell) + 1
    relevant = (q1 + orad > lo1) & (q1 - orad < hi1) & (q2 + orad > lo2) & (q2 - orad < hi2)
    g1, g2 = (q1 - lo1) / cell, (q2 - lo2) / cell
    gr = orad / cell
    sel = np.flatnonzero(relevant)
    u0, u1, v0, v1 = _pixel_ranges(g1[sel] - gr[sel], g1[sel] + gr[sel], g2[sel] - gr[sel], g2[sel] + gr[sel],
                                   width=gw, height=gh)
    ri, gv = _expand_rows(v0, v1)
    a, b = _circle_row_spans(g1[sel][ri], (gv - g2[sel][ri]) ** 2, gr[sel][ri] ** 2, u0[ri], u1[ri])
    idx, gu, gv = _expand_spans(ri, gv, a, b)
    oi = sel[idx]
    cellidx = gv * gw + gu
    hmap = np.full(gw * gh, -np.inf)
    np.maximum.at(hmap, cellidx, h[oi])
    idmap = np.full(gw * gh, -1, dtype=np.int64)
    win = h[oi] == hmap[cellidx]
    idmap[cellidx[win]] = oid[oi][win]
    pc = np.clip(((p2 - lo2) / cell).astype(np.int64), 0, gh - 1) * gw + np.clip(((p1 - lo1) / cell).astype(np.int64), 0, gw - 1)
    shadowed = (hmap[pc] > ph + 0.01) & (idmap[pc] != own)
    return np.where(shadowed, 0.0, 1.0)


def _circle_row_spans(c, dv2, r2, u0, u1):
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


def _row_texture(rng: np.random.Generator, scene: Scene, H: int, W: int, need: np.ndarray | None = None) -> np.ndarray:
    """The far row in image space: many small blurred leaves in dull greens, rare far fruit, (H, W, 3) float32.

    Drawn at half resolution (it is out of focus and far away) and upsampled. With `need` ((H, W) bool), only the
    leaves that can reach those pixels through the blur and the upsampling are drawn: the same values there.
    """
    import cv2

    h, w = max(2, H // 2), max(2, W // 2)
    img = np.empty((h, w, 3), dtype=np.float32)
    img[:] = (scene.row_color * 0.8).astype(np.float32)
    img *= (0.75 + 0.35 * _value_noise(rng, (h, w), (max(3, h // 25), max(3, w // 25))))[..., None]
    n = int(w * h / 60)
    xs, ys = rng.uniform(0, w, n), rng.uniform(0, h, n)
    size = np.maximum(1.0, rng.uniform(0.6, 1.4, n) * (0.045 * scene.extra["fx"] / 2 / scene.row_z))
    ang = rng.uniform(0, 180, n)
    shade_v = rng.uniform(0.55, 1.45, n)
    fruit = rng.random(n) < 0.004
    fruit_col = np.array([0.45, 0.16, 0.12]) if scene.extra["main_variety"] != 2 else np.array([0.55, 0.62, 0.3])
    cols = np.where(fruit[:, None], fruit_col[None, :] * np.minimum(shade_v, 1.0)[:, None],
                    scene.row_color[None, :] * shade_v[:, None])
    ax0 = np.where(fruit, (size * 0.8).astype(np.int64) + 1, size.astype(np.int64) + 1)
    ax1 = np.where(fruit, (size * 0.8).astype(np.int64) + 1, (size * 0.45).astype(np.int64) + 1)
    cu, cv_ = xs.astype(np.int64), ys.astype(np.int64)
    draw = np.ones(n, dtype=bool)
    if need is not None:
        # half-resolution pixels the needed ones interpolate from (within 1), widened by the blur's radius (3) + 1
        # near[y, x] = 1 where some needed pixel (v, u) has min(v * h // H, h - 1) == y, min(u * w // W, w - 1) == x:
        # OR-reduced over the runs of rows, then of columns, that map to one half-resolution pixel
        near = np.zeros((h, w), dtype=np.uint8)
        ys = np.minimum(np.arange(H) * h // H, h - 1)
        xs_ = np.minimum(np.arange(W) * w // W, w - 1)
        r0 = np.flatnonzero(np.concatenate([[True], ys[1:] != ys[:-1]]))
        c0 = np.flatnonzero(np.concatenate([[True], xs_[1:] != xs_[:-1]]))
        red = np.maximum.reduceat(np.maximum.reduceat(need.view(np.uint8), r0, axis=0), c0, axis=1)
        near[ys[r0][:, None], xs_[c0][None, :]] = red
        near = cv2.dilate(near, np.ones((11, 11), np.uint8))
        ii = np.zeros((h + 1, w + 1), dtype=np.int64)
        ii[1:, 1:] = near.cumsum(0).cumsum(1)
        rad = np.maximum(ax0, ax1) + 2
        x0, x1 = np.clip(cu - rad, 0, w), np.clip(cu + rad + 1, 0, w)
        y0, y1 = np.clip(cv_ - rad, 0, h), np.clip(cv_ + rad + 1, 0, h)
        draw = (ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]) > 0
    for k in np.flatnonzero(draw).tolist():
        cv2.ellipse(img, (int(cu[k]), int(cv_[k])), (int(ax0[k]), int(ax1[k])), float(ang[k]), 0, 360,
                    tuple(cols[k].tolist()), -1)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    return cv2.resize(img, (W, H), interpolation=cv2.INTER_LINEAR)


def shade(scene: Scene, intr: CameraIntrinsics, zbuf: np.ndarray, ids: np.ndarray, *,
          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(colour uint8, semantic uint8, specular float32) for a rasterised view. float32 throughout."""
    import cv2

    f32 = np.float32
    H, W = zbuf.shape
    S, D, C = scene.spheres, scene.discs, scene.cones
    n_s, n_d = len(S.radius), len(D.a)
    flat_ids = ids.ravel()
    zf = zbuf.ravel()
    ray_x = ((np.arange(W) - intr.cx) / intr.fx).astype(f32)
    ray_y = ((np.arange(H) - intr.cy) / intr.fy).astype(f32)
    dx = np.broadcast_to(ray_x[None, :], (H, W)).ravel()
    dy = np.broadcast_to(ray_y[:, None], (H, W)).ravel()
    n_px = H * W
    albedo = np.zeros((n_px, 3), dtype=f32)
    normal = np.zeros((n_px, 3), dtype=f32)
    normal[:, 2] = -1.0
    spec_k = np.zeros(n_px, dtype=f32)
    spec_n = np.full(n_px, 20.0, dtype=f32)
    translucent = np.zeros(n_px, dtype=f32)
    semantic = np.zeros(n_px, dtype=np.uint8)
    sky = flat_ids == SKY
    noise_rng = np.random.Generator(np.random.PCG64(scene.extra["noise_seed"]))

    obj = np.flatnonzero(flat_ids >= 0)
    z = zf[obj]
    P = np.column_stack([dx[obj] * z, dy[obj] * z, z])  # float64: exact points
    gid = flat_ids[obj]

    # spheres: apples and joints
    m = gid < n_s
    if m.any():
        pi, si = obj[m], gid[m]
        n = ((P[m] - S.center[si]) / S.radius[si, None]).astype(f32)
        normal[pi] = n
        apple = S.cls[si] == CLASS_APPLE
        tex = np.zeros(len(si), dtype=f32)
        for k, amp in enumerate((0.5, 0.3, 0.15, 0.08)):
            tex += amp * np.sin(np.einsum("ij,ij->i", n, S.texture[si, k, :3].astype(f32)) + S.texture[si, k, 3].astype(f32))
        pole = S.pole[si].astype(f32)
        cp = np.einsum("ij,ij->i", n, pole)
        e1 = _perp(pole)
        e2 = np.cross(pole, e1)
        lon = np.arctan2(np.einsum("ij,ij->i", n, e2), np.einsum("ij,ij->i", n, e1))
        streak = 0.5 + 0.5 * np.sin(lon * 13.0 + 4.0 * tex + 2.5 * np.sin(lon * 3.0 + 2.0 * cp))
        base, second = S.color[si].astype(f32), S.color2[si].astype(f32)
        var = S.variety[si]
        blush = _smoothstep(-0.5, 0.6, np.einsum("ij,ij->i", n, S.blush_dir[si].astype(f32)) + 0.4 * tex)
        alb = base * (0.92 + 0.12 * tex)[:, None]
        red = var == 0
        alb[red] = base[red] * (0.9 + 0.15 * streak[red])[:, None]
        bottom = (_smoothstep(-0.1, -0.8, cp[red]) * 0.55 * (1.0 - blush[red]))[:, None]
        alb[red] = alb[red] * (1 - bottom) + second[red] * bottom
        bi = var == 1
        mix = (blush[bi] * (0.7 + 0.3 * streak[bi]))[:, None]
        alb[bi] = base[bi] * (1 - mix) + second[bi] * mix
        gr = var == 2
        gm = 0.3 * blush[gr][:, None]
        alb[gr] = alb[gr] * (1 - gm) + second[gr] * gm
        cavity = 0.5 + 0.5 * _smoothstep(0.97, 0.86, cp) * _smoothstep(-0.97, -0.9, cp)
        alb *= np.where(apple, cavity, 1.0).astype(f32)[:, None]
        joint = ~apple
        alb[joint] = base[joint] * (0.85 + 0.3 * tex[joint, None])
        albedo[pi] = alb
        spec_k[pi] = np.where(apple, S.specular[si], 0.02)
        spec_n[pi] = np.where(apple, 30.0, 8.0)
        semantic[pi] = S.cls[si]

    # leaves
    m = (gid >= n_s) & (gid < n_s + n_d)
    if m.any():
        pi, li = obj[m], gid[m] - n_s
        Pm = P[m]
        n = D.normal.astype(f32)[li]
        flip = np.einsum("ij,ij->i", n, Pm.astype(f32)) > 0  # facing away from the camera
        n[flip] *= -1
        normal[pi] = n
        s1, s2 = _leaf_coords(D.center, D.axis, D.normal, D.a, D.b, li, Pm[:, 0], Pm[:, 1], Pm[:, 2])
        s1, s2 = s1.astype(f32), s2.astype(f32)
        vein = 1.0 + 0.3 * _smoothstep(0.1, 0.0, np.abs(s2)) + 0.07 * np.sin(s1 * 11.0 + np.abs(s2) * 7.0)
        edge = 1.0 - 0.12 * _smoothstep(0.7, 1.0, s1 * s1 + s2 * s2)
        albedo[pi] = D.color.astype(f32)[li] * (vein * edge)[:, None] * np.where(flip, 0.8, 1.0).astype(f32)[:, None]
        spec_k[pi] = 0.28
        spec_n[pi] = 12.0
        translucent[pi] = 0.45
    # cones: branches, trunk, stems
    m = gid >= n_s + n_d
    if m.any():
        pi, ci = obj[m], gid[m] - n_s - n_d
        ax = C.axis[ci]
        q = P[m] - C.start[ci]
        s = np.einsum("ij,ij->i", q, ax)
        radial = q - s[:, None] * ax
        rn = (radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)).astype(f32)
        k = ((C.r1[ci] - C.r0[ci]) / C.length[ci]).astype(f32)[:, None]
        n = rn - k * ax.astype(f32)
        normal[pi] = n / np.linalg.norm(n, axis=1, keepdims=True)
        pa = _perp(ax.astype(f32))
        ang = np.arctan2(np.einsum("ij,ij->i", rn, pa), np.einsum("ij,ij->i", rn, np.cross(ax.astype(f32), pa)))
        s = s.astype(f32)
        bark = 0.85 + 0.12 * np.sin(s * 90.0 + 2.0 * np.sin(ang * 3.0)) + 0.08 * np.sin(ang * 7.0 + s * 23.0)
        albedo[pi] = C.color.astype(f32)[ci] * bark[:, None]
        spec_k[pi] = 0.03
        semantic[pi] = C.cls[ci]

    # ground: grass and soil
    g = np.flatnonzero(flat_ids == GROUND)
    if len(g):
        gx, gz = dx[g] * zf[g].astype(f32), zf[g].astype(f32)
        tex = 0.5 * np.sin(gx * 5.0 + np.sin(gz * 2.0) * 2.0) + 0.5 * np.sin(gz * 4.0 + gx * 2.0)
        fine = _value_noise(noise_rng, (H, W), (max(2, H // 4), max(2, W // 4))).ravel()[g]
        albedo[g] = scene.grass.astype(f32) * (0.85 + 0.15 * tex + 0.15 * fine)[:, None]
        normal[g] = [0.0, -1.0, 0.0]
    rpx = np.flatnonzero(flat_ids == ROW)
    if len(rpx):
        albedo[rpx] = _row_texture(noise_rng, scene, H, W, need=(flat_ids == ROW).reshape(H, W)).reshape(-1, 3)[rpx]
        normal[rpx] = [0.0, -0.5, -0.85]

    # lighting: on whole-frame arrays (the sky is overwritten afterwards), the specular term on objects only
    L = scene.sun.astype(f32)
    sh = np.ones(n_px, dtype=f32)
    if len(obj):
        sh[obj] = _shadow(scene, P, gid)
    sh = cv2.GaussianBlur(sh.reshape(H, W), (0, 0), 1.2).ravel()
    ndl = normal @ L
    diffuse = np.maximum(ndl, 0.0) + translucent * np.maximum(-ndl, 0.0)
    # the specular term: only objects have spec_k > 0 (it is exactly 0 on ground, row and sky)
    spec = np.zeros(n_px, dtype=f32)
    if len(obj):
        odx, ody = dx[obj], dy[obj]
        view = np.empty((len(obj), 3), dtype=f32)
        view[:, 0], view[:, 1], view[:, 2] = -odx, -ody, -1.0
        view /= np.sqrt(odx * odx + ody * ody + 1.0)[:, None]
        half = view + L
        half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
        nh = np.maximum(np.einsum("ij,ij->i", normal[obj], half), 1e-6)
        spec[obj] = np.where(ndl[obj] > 0, spec_k[obj] * np.exp(spec_n[obj] * np.log(nh)) * sh[obj], f32(0.0))
    is_obj = flat_ids >= 0
    depth_in = np.clip((np.where(is_obj, zf, 0.0).astype(f32) - f32(scene.canopy_z - 0.15)) / f32(0.5), 0.0, 1.0)
    ao = np.where(is_obj, 1.0 - 0.5 * depth_in, np.where(flat_ids == ROW, f32(0.6), f32(0.9))).astype(f32)
    sky_light = 0.8 + 0.2 * np.clip(-normal[:, 1], 0.0, 1.0)
    light = f32(scene.ambient) * ao * sky_light + f32(scene.sun_strength) * diffuse * sh * (0.6 + 0.4 * ao)
    color = albedo * light[:, None]
    if len(obj):  # spec is exactly 0 off objects: adding it to the whole frame changes only the objects
        color += spec[:, None] * np.array([1.0, 0.98, 0.92], dtype=f32)
    spec_full = spec
    if sky.any():
        tvert = np.clip(np.broadcast_to(np.arange(H, dtype=f32)[:, None] / H, (H, W)).ravel()[sky], 0.0, 1.0)[:, None]
        color[sky] = scene.sky_top.astype(f32) * (1 - tvert) + scene.sky_bottom.astype(f32) * tvert
    color = color.reshape(H, W, 3)
    r2 = (ray_x[None, :] * intr.fx / W) ** 2 + (ray_y[:, None] * intr.fy / H) ** 2
    color *= (1.0 - 0.3 * r2)[..., None] * (scene.exposure * scene.white_balance).astype(f32)
    color = cv2.GaussianBlur(color, (0, 0), 0.6)
    color += rng.standard_normal(size=color.shape, dtype=f32) * f32(0.008)
    img = np.clip(color * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img, semantic.reshape(H, W), spec_full.reshape(H, W)


def render(scene: Scene, intr: CameraIntrinsics, *, rng: np.random.Generator) -> Rendered:
    zbuf, ids, disc_pixels = rasterize(scene, intr)
    color, semantic, spec = shade(scene, intr, zbuf, ids, rng=rng)
    semantic[(ids < 0)] = CLASS_BACKGROUND
    return Rendered(color=color, z_true=zbuf, prim=ids, semantic=semantic, specular=spec, disc_pixels=disc_pixels)


__all__ = ["CLASS_APPLE", "CLASS_BRANCH", "GROUND", "ROW", "SKY", "Rendered", "rasterize", "render", "shade",
           "sphere_bounds", "hit_spheres"]
