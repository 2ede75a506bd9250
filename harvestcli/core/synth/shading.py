"""Deferred shading of a rasterised synthetic view: albedo and normals only for the visible point of each pixel
(apples' streaks and blush, leaves' veins, bark, grass, the blurred far row), sun and sky light, a shadow map, the
specular term (which the depth sensor's dropouts use), vignetting, white balance and sensor noise. float32 throughout.

Shadows come from a light-space map (an orthographic view from the sun) into which every occluder is splatted as a
disc.
"""

from __future__ import annotations

import numpy as np

from harvestcli.core.records import CameraIntrinsics
from harvestcli.core.synth.fragments import circle_row_spans, expand_rows, expand_spans, pixel_ranges
from harvestcli.core.synth.primitives import leaf_coords
from harvestcli.core.synth.raster import GROUND, ROW, SKY
from harvestcli.core.synth.scene import CLASS_APPLE, Scene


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
    u0, u1, v0, v1 = pixel_ranges(g1[sel] - gr[sel], g1[sel] + gr[sel], g2[sel] - gr[sel], g2[sel] + gr[sel],
                                   width=gw, height=gh)
    ri, gv = expand_rows(v0, v1)
    a, b = circle_row_spans(g1[sel][ri], (gv - g2[sel][ri]) ** 2, gr[sel][ri] ** 2, u0[ri], u1[ri])
    idx, gu, gv = expand_spans(ri, gv, a, b)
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
        s1, s2 = leaf_coords(D.center, D.axis, D.normal, D.a, D.b, li, Pm[:, 0], Pm[:, 1], Pm[:, 2])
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

