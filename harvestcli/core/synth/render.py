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

from .scene import CLASS_APPLE, CLASS_BACKGROUND, CLASS_BRANCH, Scene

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
    qx, qy, qz = px - center[idx, 0], py - center[idx, 1], pz - center[idx, 2]
    s1 = (qx * axis[idx, 0] + qy * axis[idx, 1] + qz * axis[idx, 2]) / a[idx]
    s2 = (qx * e2[idx, 0] + qy * e2[idx, 1] + qz * e2[idx, 2]) / b[idx]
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
    p = _leaf_params(center, axis, normal, a, b)[idx]
    dx = ((u - intr.cx) / intr.fx).astype(np.float32)
    dy = ((v - intr.cy) / intr.fy).astype(np.float32)
    denom = p[:, 0] * dx + p[:, 1] * dy + p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        t = p[:, 3] / denom
        s1 = t * (p[:, 4] * dx + p[:, 5] * dy + p[:, 6]) - p[:, 7]
        s2 = t * (p[:, 8] * dx + p[:, 9] * dy + p[:, 10]) - p[:, 11]
        inside = (t > 0) & (np.abs(denom) > 1e-6) & _leaf_inside(s1, s2)
    out = np.full(len(idx), np.inf)
    out[inside] = t[inside]
    return out


def _cone_bounds(start, axis, length, r0, r1, intr: CameraIntrinsics):
    end = start + axis * length[:, None]
    b0 = sphere_bounds(start, r0, intr)
    b1 = sphere_bounds(end, r1, intr)
    return (np.minimum(b0[0], b1[0]), np.maximum(b0[1], b1[1]), np.minimum(b0[2], b1[2]), np.maximum(b0[3], b1[3]))


def hit_cones(start, axis, length, r0, r1, idx, u, v, intr: CameraIntrinsics):
    """Near intersection of each ray with its tapered cylinder's side (caps are covered by the joint spheres)."""
    dx, dy = _rays(u, v, intr)
    A, w = start[idx], axis[idx]
    L = length[idx]
    k = (r1[idx] - r0[idx]) / L
    ds = dx * w[:, 0] + dy * w[:, 1] + w[:, 2]
    as_ = np.einsum("ij,ij->i", A, w)
    dpx, dpy, dpz = dx - ds * w[:, 0], dy - ds * w[:, 1], 1.0 - ds * w[:, 2]
    ap = A - as_[:, None] * w
    alpha = r0[idx] - k * as_
    beta = k * ds
    qa = dpx * dpx + dpy * dpy + dpz * dpz - beta * beta
    qb = dpx * ap[:, 0] + dpy * ap[:, 1] + dpz * ap[:, 2] + alpha * beta
    qc = np.einsum("ij,ij->i", ap, ap) - alpha * alpha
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
        idx, u, v = _expand(*_pixel_ranges(*sphere_bounds(S.center, S.radius, intr), width=W, height=H))
        add(idx, u, v, hit_spheres(S.center, S.radius, idx, u, v, intr), 0)
    if n_d:
        idx, u, v = _expand(*_pixel_ranges(*_disc_bounds(D.center, D.axis, D.normal, D.a, D.b, intr), width=W, height=H))
        add(idx, u, v, hit_discs(D.center, D.axis, D.normal, D.a, D.b, idx, u, v, intr), n_s)
    if len(C.length):
        idx, u, v = _expand(*_pixel_ranges(*_cone_bounds(C.start, C.axis, C.length, C.r0, C.r1, intr),
                                          width=W, height=H))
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
    dy = ((np.arange(H) - intr.cy) / intr.fy)[:, None] * np.ones((1, W))
    with np.errstate(divide="ignore"):
        zg = np.where(dy > 1e-6, scene.ground_y / dy, np.inf)
    top_rng = np.random.Generator(np.random.PCG64(scene.extra["noise_seed"] + 1))
    coarse = np.interp(np.arange(W), np.linspace(0, W - 1, 6), top_rng.normal(size=6))
    fine = np.interp(np.arange(W), np.linspace(0, W - 1, 24), top_rng.normal(size=24))
    top = scene.row_top_y + (0.3 * coarse + 0.06 * fine) * scene.row_z / 4.0
    row_hit = (dy * scene.row_z >= top[None, :]) & (scene.row_z < zg)
    zr = np.where(row_hit, scene.row_z, np.inf)
    zbg = np.minimum(zg, zr)
    bg_id = np.where(zr < zg, ROW, np.where(np.isfinite(zg), GROUND, SKY)).astype(np.int32)
    behind = zbg < zbuf
    zbuf = np.where(behind, zbg, zbuf)
    ids = np.where(behind, bg_id, ids)

    disc_pixels = np.zeros(scene.n_apples, dtype=np.int64)
    if scene.n_apples:
        na = scene.n_apples
        c, r = S.center[:na], S.radius[:na]
        idx, u, v = _expand(*_pixel_ranges(*sphere_bounds(c, r, intr), width=None, height=None))
        t = hit_spheres(c, r, idx, u, v, intr)
        disc_pixels = np.bincount(idx[np.isfinite(t)], minlength=na).astype(np.int64)
    return zbuf, ids, disc_pixels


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
    q1, q2, h = oc @ e1, oc @ e2, oc @ L
    p1, p2, ph = points @ e1, points @ e2, points @ L
    lo1, hi1, lo2, hi2 = p1.min() - 0.05, p1.max() + 0.05, p2.min() - 0.05, p2.max() + 0.05
    cell = max(0.004, (hi1 - lo1) / 480.0, (hi2 - lo2) / 480.0)
    gw, gh = int((hi1 - lo1) / cell) + 1, int((hi2 - lo2) / cell) + 1
    relevant = (q1 + orad > lo1) & (q1 - orad < hi1) & (q2 + orad > lo2) & (q2 - orad < hi2)
    g1, g2 = (q1 - lo1) / cell, (q2 - lo2) / cell
    gr = orad / cell
    sel = np.flatnonzero(relevant)
    idx, gu, gv = _expand(*_pixel_ranges(g1[sel] - gr[sel], g1[sel] + gr[sel], g2[sel] - gr[sel], g2[sel] + gr[sel],
                                         width=gw, height=gh))
    oi = sel[idx]
    inside = (gu - g1[oi]) ** 2 + (gv - g2[oi]) ** 2 <= gr[oi] ** 2
    oi, cellidx = oi[inside], (gv * gw + gu)[inside]
    hmap = np.full(gw * gh, -np.inf)
    np.maximum.at(hmap, cellidx, h[oi])
    idmap = np.full(gw * gh, -1, dtype=np.int64)
    win = h[oi] == hmap[cellidx]
    idmap[cellidx[win]] = oid[oi][win]
    pc = np.clip(((p2 - lo2) / cell).astype(np.int64), 0, gh - 1) * gw + np.clip(((p1 - lo1) / cell).astype(np.int64), 0, gw - 1)
    shadowed = (hmap[pc] > ph + 0.01) & (idmap[pc] != own)
    return np.where(shadowed, 0.0, 1.0)


def _row_texture(rng: np.random.Generator, scene: Scene, H: int, W: int) -> np.ndarray:
    """The far row in image space: many small blurred leaves in dull greens, rare far fruit, (H, W, 3) float32.

    Drawn at half resolution (it is out of focus and far away) and upsampled.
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
    for x, y, sz, an, sv, fr in zip(xs, ys, size, ang, shade_v, fruit):
        col = (fruit_col * min(sv, 1.0)) if fr else (scene.row_color * sv)
        axes = (int(sz) + 1, int(sz * 0.45) + 1) if not fr else (int(sz * 0.8) + 1, int(sz * 0.8) + 1)
        cv2.ellipse(img, (int(x), int(y)), axes, float(an), 0, 360, tuple(float(c) for c in col), -1)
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
        n = D.normal[li].astype(f32)
        flip = np.einsum("ij,ij->i", n, Pm.astype(f32)) > 0  # facing away from the camera
        n[flip] *= -1
        normal[pi] = n
        s1, s2 = _leaf_coords(D.center, D.axis, D.normal, D.a, D.b, li, Pm[:, 0], Pm[:, 1], Pm[:, 2])
        s1, s2 = s1.astype(f32), s2.astype(f32)
        vein = 1.0 + 0.3 * _smoothstep(0.1, 0.0, np.abs(s2)) + 0.07 * np.sin(s1 * 11.0 + np.abs(s2) * 7.0)
        edge = 1.0 - 0.12 * _smoothstep(0.7, 1.0, s1 * s1 + s2 * s2)
        albedo[pi] = D.color[li].astype(f32) * (vein * edge)[:, None] * np.where(flip, 0.8, 1.0).astype(f32)[:, None]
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
        albedo[pi] = C.color[ci].astype(f32) * bark[:, None]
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
        albedo[rpx] = _row_texture(noise_rng, scene, H, W).reshape(-1, 3)[rpx]
        normal[rpx] = [0.0, -0.5, -0.85]

    # lighting: on whole-frame arrays (the sky is overwritten afterwards)
    L = scene.sun.astype(f32)
    sh = np.ones(n_px, dtype=f32)
    if len(obj):
        sh[obj] = _shadow(scene, P, gid)
    sh = cv2.GaussianBlur(sh.reshape(H, W), (0, 0), 1.2).ravel()
    ndl = normal @ L
    diffuse = np.maximum(ndl, 0.0) + translucent * np.maximum(-ndl, 0.0)
    view = np.empty((n_px, 3), dtype=f32)
    view[:, 0], view[:, 1], view[:, 2] = -dx, -dy, -1.0
    view /= np.sqrt(dx * dx + dy * dy + 1.0)[:, None]
    half = view + L
    half /= np.sqrt(np.einsum("ij,ij->i", half, half))[:, None]
    nh = np.maximum(np.einsum("ij,ij->i", normal, half), 1e-6)
    spec = np.where(ndl > 0, spec_k * np.exp(spec_n * np.log(nh)) * sh, f32(0.0))
    is_obj = flat_ids >= 0
    depth_in = np.clip((np.where(is_obj, zf, 0.0).astype(f32) - f32(scene.canopy_z - 0.15)) / f32(0.5), 0.0, 1.0)
    ao = np.where(is_obj, 1.0 - 0.5 * depth_in, np.where(flat_ids == ROW, f32(0.6), f32(0.9))).astype(f32)
    sky_light = 0.8 + 0.2 * np.clip(-normal[:, 1], 0.0, 1.0)
    light = f32(scene.ambient) * ao * sky_light + f32(scene.sun_strength) * diffuse * sh * (0.6 + 0.4 * ao)
    color = albedo * light[:, None] + spec[:, None] * np.array([1.0, 0.98, 0.92], dtype=f32)
    spec[sky] = 0.0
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
