"""Refining a sphere fit from its Hough cell: `ray_polish`, the robust maximum-likelihood sphere under the depth
sensor's noise (Levenberg-Marquardt on the Huber loss of each point's depth residual along its viewing ray, scaled
by `depth_sigma(z)`, with optional one-sided silhouette residuals of the mask's outline), and `radial_polish`, the
earlier Gauss-Newton on the radial residuals of the shell's points. `sphere.fit_hough` calls them (see its module
docstring for why the Hough cell decides the basin and the polish the precision).
"""

from __future__ import annotations

import numpy as np


def depth_sigma(z: np.ndarray, sigma_at_1m_m: float, quant_m: float = 0.001) -> np.ndarray:
    """Depth noise SD per point: sigma_at_1m·z² (RealSense D4xx-like) with the quantisation step's q²/12."""
    return np.sqrt((sigma_at_1m_m * z * z) ** 2 + quant_m * quant_m / 12.0 + 1e-12)


def radial_polish(p: np.ndarray, center: np.ndarray, radius: float, *, tol_m: float, r_min: float, r_max: float,
            iterations: int = 3) -> tuple[np.ndarray, float]:
    """Gauss-Newton on the geometric sphere residuals of the shell inliers; the radius is kept in range."""
    c, r = center.copy(), float(radius)
    d = np.linalg.norm(p - c, axis=1)
    inl = np.abs(d - r) <= tol_m
    if inl.sum() < 8:
        return c, r
    x = p[inl]
    for _ in range(iterations):
        diff = x - c
        dist = np.linalg.norm(diff, axis=1)
        u = diff / np.maximum(dist, 1e-12)[:, None]
        res = dist - r
        J = np.hstack([-u, -np.ones((len(x), 1))])  # d res / d (c, r)
        delta, *_ = np.linalg.lstsq(J, -res, rcond=None)
        c_new, r_new = c + delta[:3], r + delta[3]
        if not (r_min <= r_new <= r_max):  # radius at its bound: refit the centre alone
            r_new = min(max(r_new, r_min), r_max)
            delta_c, *_ = np.linalg.lstsq(-u, -(dist - r_new), rcond=None)
            c_new = c + delta_c
        if np.linalg.norm(c_new - c) > 2 * tol_m + 0.002:  # keep to the Hough cell's basin
            break
        c, r = c_new, float(r_new)
    return c, r


def _ray_residuals(t: np.ndarray, u: np.ndarray, sigma: np.ndarray, lateral: np.ndarray, c: np.ndarray,
                   r: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised residuals (N,) and their Jacobian (N, 4) w.r.t. (c, r) of points at range `t` along unit rays
    `u` against the sphere (c, r): where the ray meets the sphere well inside its silhouette, the depth residual
    along the ray, (t - t*) / sigma, t* the near intersection (the sensor's error acts along the ray); near the
    silhouette and for rays that miss, the radial residual scaled as a Sampson distance,
    (|p - c| - r) / sqrt(sigma² (n·u)² + lateral²), n the sphere's normal towards p.

    Both Jacobians have the form d res / dc = α u + β c, so only scalars per point are formed."""
    b = u @ c  # the ray's parameter nearest to the centre
    cc = float(c @ c)
    disc = r * r - (cc - b * b)  # r² - (distance of the centre from the ray)²
    hit = disc > (0.25 * r) ** 2  # incidence below about 75°
    s = np.sqrt(np.maximum(disc, (0.25 * r) ** 2))
    dist = np.sqrt(np.maximum(t * t - 2.0 * t * b + cc, 1e-18))  # |p - c|
    cos = (t - b) / dist  # n·u
    sc = np.sqrt((sigma * cos) ** 2 + lateral * lateral)
    res = np.where(hit, (t - b + s) / sigma, (dist - r) / sc)
    inv_h = 1.0 / (s * sigma)
    inv_m = 1.0 / (dist * sc)
    alpha = np.where(hit, (b - s) * inv_h, -t * inv_m)
    beta = np.where(hit, -inv_h, inv_m)
    J = np.empty((len(t), 4))
    J[:, :3] = alpha[:, None] * u
    J[:, :3] += beta[:, None] * c
    J[:, 3] = np.where(hit, r * inv_h, -1.0 / sc)
    return res, J


def _huber_weights(e: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(e)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def _huber_cost(e: np.ndarray, k: float) -> float:
    a = np.abs(e)
    return float(np.sum(np.where(a <= k, 0.5 * a * a, k * (a - 0.5 * k))))


def _silhouette_residuals(rays: np.ndarray, c: np.ndarray, r: float, *, sign: float,
                          scale: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided silhouette residuals of unit rays: `sign` +1 for rays that must meet the sphere (mask pixels),
    residual (d - r) / scale where the ray passes at d > r from the centre; -1 for rays that must pass it
    (background just outside the mask), (r - d) / scale where d < r; 0 otherwise."""
    b = rays @ c
    perp = c[None, :] - b[:, None] * rays
    d = np.sqrt(np.einsum("ij,ij->i", perp, perp))
    g = sign * (d - r)
    active = g > 0
    res = np.where(active, g / scale, 0.0)
    J = np.zeros((len(rays), 4))
    k = np.where(active, sign / (scale * np.maximum(d, 1e-12)), 0.0)
    J[:, :3] = k[:, None] * perp
    J[:, 3] = np.where(active, -sign / scale, 0.0)
    return res, J


def ray_polish(points: np.ndarray, center: np.ndarray, radius: float, *, sigma_m: np.ndarray, r_min: float,
               r_max: float, lateral_m: np.ndarray | None = None, huber_k: float = 2.0, iterations: int = 8,
               max_move_m: float | None = None, step_tol_m: float = 2e-5, inside_rays: np.ndarray | None = None,
               outside_rays: np.ndarray | None = None, pixel_rad: float = 0.5 / 615.0) -> tuple[np.ndarray, float]:
    """Robust maximum-likelihood sphere under the depth sensor's noise: Levenberg-Marquardt on the Huber loss of
    the along-ray depth residuals (`_ray_residuals`), the radius kept in [r_min, r_max] (a step that leaves the
    range is redone with the radius at the bound). `sigma_m` (N,) the depth noise of each point;
    `max_move_m` (default 2.5 r_max) keeps the result near the start: beyond it the start is returned.

    The silhouette, when given: `inside_rays` (mask pixels without depth) must meet the sphere and
    `outside_rays` (background pixels bordering the mask) must pass it, one-sided residuals in units of
    `pixel_rad` (the outline's uncertainty as an angle: a fraction of a pixel for exact masks, a few pixels
    for predicted ones) times the points' median depth, under the same Huber loss. The outline pins the
    lateral centre and the angular radius where the depth alone (a few noisy millimetres of sag on a far cap)
    cannot."""
    p = np.asarray(points, dtype=np.float64)
    t = np.linalg.norm(p, axis=1)
    u = p / np.maximum(t, 1e-12)[:, None]
    sigma = np.asarray(sigma_m, dtype=np.float64)
    lateral = 0.0016 * t if lateral_m is None else np.asarray(lateral_m, dtype=np.float64)
    sil = [(np.asarray(rr, dtype=np.float64).reshape(-1, 3), sign) for rr, sign in ((inside_rays, 1.0),
                                                                                    (outside_rays, -1.0))
           if rr is not None and len(rr)]
    scale = pixel_rad * float(np.median(p[:, 2]))

    def residuals(c: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
        e, J = _ray_residuals(t, u, sigma, lateral, c, r)
        if not sil:
            return e, J
        parts = [(e, J)] + [_silhouette_residuals(rr, c, r, sign=sign, scale=scale) for rr, sign in sil]
        return np.concatenate([a for a, _ in parts]), np.concatenate([b for _, b in parts])

    c0, r0 = np.asarray(center, dtype=np.float64).copy(), min(max(float(radius), r_min), r_max)
    c, r = c0.copy(), r0
    e, J = residuals(c, r)
    cost = _huber_cost(e, huber_k)
    lam = 1e-3
    for _ in range(iterations):
        w = _huber_weights(e, huber_k)
        A = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ e
        improved = small = False
        for _ in range(6):
            damp = A + lam * np.diag(np.diag(A) + 1e-9)
            try:
                delta = -np.linalg.solve(damp, g)
            except np.linalg.LinAlgError:
                break
            r_new = r + delta[3]
            if not (r_min <= r_new <= r_max):  # radius at its bound: the centre alone
                r_new = min(max(r_new, r_min), r_max)
                try:
                    dc = -np.linalg.solve(damp[:3, :3], g[:3] + A[:3, 3] * (r_new - r))
                except np.linalg.LinAlgError:
                    break
                delta = np.append(dc, r_new - r)
            c_new = c + delta[:3]
            e_new, J_new = residuals(c_new, r_new)
            cost_new = _huber_cost(e_new, huber_k)
            if cost_new < cost:
                improved = True
                small = np.linalg.norm(delta[:3]) < step_tol_m and abs(delta[3]) < step_tol_m
                c, r, e, J, cost = c_new, float(r_new), e_new, J_new, cost_new
                lam = max(lam / 4.0, 1e-7)
                break
            lam *= 8.0
        if not improved or small:
            break
    limit = 2.5 * r_max if max_move_m is None else max_move_m
    if not np.all(np.isfinite(c)) or np.linalg.norm(c - c0) > limit:
        return c0, r0
    return c, r

