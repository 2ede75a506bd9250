"""Sphere fits to the visible points of a fruit: the 3D sphere Hough transform (SPEC §4) and two baselines.

- `fit_hough`: the centre search space is a grid placed behind the visible surface along the viewing ray
  through the cloud's median point (laterally ±1.1 r_max, along the ray from -0.25 r_max to 1.25 r_max); every
  point votes, for every candidate centre, for the radius bins around its distance to it when that distance lies
  in the apple radius range and the point faces the camera on that sphere (a visible point lies on the near
  side of its fruit: the centre is farther along the point's ray than the point, within the shell tolerance).
  Votes are soft (linear in the distance between bin centres, summed over a window: a trapezoid kernel of
  half-width `tol`), so the accumulator has a unique peak instead of plateaus. Coarse to fine: the best
  few coarse cells are refined on grids 3x finer, three times; the best cell gives the centre; the radius is
  the median distance of the points in its shell, within the range. Vectorised: one matrix product and one
  `bincount` per level, no loop over points.
- `fit_ransac`: RANSAC sphere: batches of 4-point exact spheres (radius in range), most inliers within
  `tol`, refined by least squares on the inliers.
- `fit_lsq`: the plain algebraic least-squares sphere (|p|² = 2 c·p + r² - |c|²) on all points, unconstrained.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from harvestcli.core.errors import GeometryError

METHODS = ("hough", "ransac", "lsq")


@dataclass(frozen=True)
class SphereFit:
    center: np.ndarray  # (3,) metres, camera frame
    radius: float  # metres
    votes: int  # points within the shell tolerance of the fitted sphere


def shell_count(points: np.ndarray, center: np.ndarray, radius: float, tol: float) -> int:
    d = np.linalg.norm(points - center, axis=1)
    return int(np.count_nonzero(np.abs(d - radius) <= tol))


def _basis(direction: np.ndarray) -> np.ndarray:
    """Rows e1, e2, d: an orthonormal frame whose third axis is `direction`."""
    d = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, d)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(d, e1), d])


def _grid(lo: np.ndarray, hi: np.ndarray, step: float) -> np.ndarray:
    axes = [np.arange(a, b + 0.5 * step, step) for a, b in zip(lo, hi)]
    g = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel() for a in g], axis=1)


_OFFSETS = np.stack(np.meshgrid(*[np.arange(-2.0, 3.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)  # 5x5x5 cells


def _accumulate(q: np.ndarray, rays: np.ndarray, along: np.ndarray, centres: np.ndarray, *, r_min: float,
                r_max: float, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Soft Hough votes. q (N, 3) points, rays (N, 3) their unit viewing rays, along (N,) = q·ray, centres (G, 3),
    all relative to the same origin. Returns (best votes per centre (G,), best radius per centre (G,)).

    Each (centre, point) distance votes linearly into the two radius bins around it (bins h = tol/2 apart); the
    accumulator is then summed over windows of 3 bins, which makes the kernel a trapezoid of half-width 2h = tol.
    Centres are processed in blocks so the (block, N) temporaries stay in cache.
    """
    h = tol / 2.0
    nb = int(math.ceil((r_max - r_min) / h)) + 1  # radius bin centres r_min + k·h, k = 0 .. nb-1
    width = nb + 2  # one guard bin each side: index j holds radius r_min + (j - 1)·h
    G, N = len(centres), len(q)  # noqa: N806
    qq = (q * q).sum(axis=1)
    block = max(1, 16384 // max(N, 1))
    votes = np.empty(G)
    radii = np.empty(G)
    for s in range(0, G, block):
        c = centres[s:s + block]
        g = len(c)
        d2 = c @ (-2.0 * q.T)
        d2 += qq[None, :]
        d2 += (c * c).sum(axis=1)[:, None]
        np.maximum(d2, 0.0, out=d2)
        f = np.sqrt(d2, out=d2)
        f -= r_min
        f *= 1.0 / h
        f += 1.0
        k0 = np.floor(f)
        w1 = f - k0
        valid = (k0 >= 0) & (k0 <= nb)
        valid &= (c @ rays.T) >= (along[None, :] - tol)  # (p - c)·ray <= tol: p lies on the camera's side of c
        w1 *= valid
        w0 = valid - w1
        k0[~valid] = 0
        idx = k0.astype(np.int64)
        idx += (np.arange(g, dtype=np.int64) * width)[:, None]
        idx = idx.ravel()
        size = g * width + 1
        acc = np.bincount(idx, weights=w0.ravel(), minlength=size)
        acc += np.bincount(idx + 1, weights=w1.ravel(), minlength=size)
        acc = acc[:g * width].reshape(g, width)
        win = acc[:, :-2] + acc[:, 1:-1] + acc[:, 2:]  # win[:, k]: the window around radius bin k
        best = np.argmax(win, axis=1)
        votes[s:s + g] = win[np.arange(g), best]
        radii[s:s + g] = r_min + best * h
    return votes, radii


def fit_hough(points: np.ndarray, *, radius_range_m: tuple[float, float], tol_m: float, top_k: int = 3,
              final_step_m: float = 0.0015, coarse_points: int = 96, fine_points: int = 200,
              polish_points: np.ndarray | None = None, lateral_prior: float = 0.05,
              rng: np.random.Generator | None = None) -> SphereFit:
    """3D sphere Hough transform, coarse to fine (see the module docstring), then a least-squares polish.

    `lateral_prior`: votes are scaled by `1 - lateral_prior·(s / r_max)²`, s the centre's distance from the
    median point's viewing ray, so that among spheres the points fit about equally well (a small patch seen
    through a gap in the leaves fits many) the one behind the patch wins.

    `tol_m`: the shell half-thickness at the finest level (about 2 sigma of the depth noise). The coarse grid has
    cells of r_max/5; each level halves the cell around the best `top_k` (then the best) cell until `final_step_m`.
    The polish: a few Gauss-Newton steps of the geometric fit (Σ (|p - c| - r)², r kept in the range) on the
    points within `tol_m` of the best cell's sphere, from `polish_points` (default: `points`) — it gives the
    centre sub-cell precision; the Hough cell decides which points count.
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 4:
        raise GeometryError(f"a sphere needs at least 4 points, got {len(p)}")
    r_min, r_max = radius_range_m
    rng = rng or np.random.default_rng(0)
    m = np.median(p, axis=0)
    B = _basis(m)  # noqa: N806 - rows e1, e2, viewing ray
    q = (p - m) @ B.T  # local frame: the viewing ray of the median is the third axis
    rays = (p / np.linalg.norm(p, axis=1)[:, None]) @ B.T
    along = np.einsum("ij,ij->i", q, rays)

    def pick(n: int) -> np.ndarray:
        return np.sort(rng.choice(len(q), size=n, replace=False)) if len(q) > n else np.arange(len(q))

    step = r_max / 5.0
    lo = np.array([-1.1 * r_max, -1.1 * r_max, -0.25 * r_max])
    hi = np.array([1.1 * r_max, 1.1 * r_max, 1.25 * r_max])
    centres = _grid(lo, hi, step)
    centres = centres[np.hypot(centres[:, 0], centres[:, 1]) <= 1.1 * r_max + 1e-9]  # a cylinder about the ray
    sub = pick(coarse_points)
    votes, _ = _accumulate(q[sub], rays[sub], along[sub], centres, r_min=r_min, r_max=r_max,
                           tol=max(tol_m, 0.9 * step))
    votes *= _prior(centres, r_max, lateral_prior)
    seeds = centres[np.argsort(-votes, kind="stable")[:top_k]]
    sub = pick(fine_points)
    qs, rs, al = q[sub], rays[sub], along[sub]
    best_c, best_r = seeds[0], 0.5 * (r_min + r_max)
    while True:
        step /= 2.0
        offs = _OFFSETS * step
        cand = (seeds[:, None, :] + offs[None, :, :]).reshape(-1, 3)
        votes, radii = _accumulate(qs, rs, al, cand, r_min=r_min, r_max=r_max, tol=max(tol_m, 0.9 * step))
        votes *= _prior(cand, r_max, lateral_prior)
        i = int(np.argmax(votes))
        best_c, best_r = cand[i], float(radii[i])
        seeds = best_c[None, :]
        if step <= final_step_m:
            break
    center = m + best_c @ B
    radius = best_r
    pp = p if polish_points is None else np.asarray(polish_points, dtype=np.float64)
    center, radius = _polish(pp, center, radius, tol_m=tol_m, r_min=r_min, r_max=r_max)
    return SphereFit(center=center, radius=radius, votes=shell_count(pp, center, radius, tol_m))


def _prior(local_centres: np.ndarray, r_max: float, weight: float) -> np.ndarray:
    s2 = (local_centres[:, 0] ** 2 + local_centres[:, 1] ** 2) / (r_max * r_max)
    return 1.0 - weight * np.minimum(s2, 4.0)


def _polish(p: np.ndarray, center: np.ndarray, radius: float, *, tol_m: float, r_min: float, r_max: float,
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
        J = np.hstack([-u, -np.ones((len(x), 1))])  # noqa: N806 - d res / d (c, r)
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


def _algebraic(q: np.ndarray) -> tuple[np.ndarray, float] | None:
    A = np.hstack([2.0 * q, np.ones((len(q), 1))])  # noqa: N806
    b = (q * q).sum(axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:3]
    r2 = float(sol[3] + c @ c)
    if not math.isfinite(r2) or r2 <= 0:
        return None
    return c, math.sqrt(r2)


def fit_lsq(points: np.ndarray, *, radius_range_m: tuple[float, float] | None = None, tol_m: float = 0.002,
            **_: object) -> SphereFit:
    """Plain algebraic least squares on all points, no radius constraint (`radius_range_m` is ignored)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 4:
        raise GeometryError(f"a sphere needs at least 4 points, got {len(p)}")
    m = p.mean(axis=0)
    res = _algebraic(p - m)
    if res is None:
        raise GeometryError("least-squares sphere fit is degenerate (coplanar points)")
    c, r = res
    center = m + c
    return SphereFit(center=center, radius=r, votes=shell_count(p, center, r, tol_m))


def fit_ransac(points: np.ndarray, *, radius_range_m: tuple[float, float], tol_m: float, iterations: int = 256,
               rng: np.random.Generator | None = None, **_: object) -> SphereFit:
    """RANSAC sphere with the radius range as a sample filter; refit by least squares on the best inliers."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 4:
        raise GeometryError(f"a sphere needs at least 4 points, got {len(p)}")
    rng = rng or np.random.default_rng(0)
    r_min, r_max = radius_range_m
    m = p.mean(axis=0)
    q = p - m
    idx = np.stack([rng.choice(len(q), size=4, replace=False) for _ in range(iterations)]) if len(q) < 64 else \
        rng.integers(0, len(q), size=(iterations, 4))
    P = q[idx]  # noqa: N806 - (K, 4, 3)
    A = np.concatenate([2.0 * P, np.ones((iterations, 4, 1))], axis=2)  # noqa: N806
    b = (P * P).sum(axis=2)
    scale = float(np.ptp(q, axis=0).max()) or 1.0
    det = np.linalg.det(A)
    good = np.abs(det) > 8.0 * 6.0 * 1e-3 * scale**3  # tetrahedron volume > 1e-3 of the cloud's size cubed
    if not np.any(good):
        return fit_lsq(p, tol_m=tol_m)
    sol = np.linalg.solve(A[good], b[good][..., None])[..., 0]
    c = sol[:, :3]
    r2 = sol[:, 3] + (c * c).sum(axis=1)
    r = np.sqrt(np.maximum(r2, 0.0))
    ok = (r2 > 0) & (r >= r_min) & (r <= r_max)
    if not np.any(ok):
        return fit_lsq(p, tol_m=tol_m)
    c, r = c[ok], r[ok]
    d = np.sqrt(np.maximum((q * q).sum(axis=1)[None, :] + (c * c).sum(axis=1)[:, None] - 2.0 * (c @ q.T), 0.0))
    inl = np.abs(d - r[:, None]) <= tol_m
    best = int(np.argmax(inl.sum(axis=1)))
    center, radius = c[best], float(r[best])
    if inl[best].sum() >= 4:
        res = _algebraic(q[inl[best]] - q[inl[best]].mean(axis=0))
        if res is not None:
            c2 = res[0] + q[inl[best]].mean(axis=0)
            if r_min <= res[1] <= r_max:
                center, radius = c2, res[1]
    center = m + center
    return SphereFit(center=center, radius=radius, votes=shell_count(p, center, radius, tol_m))


def fit_sphere(points: np.ndarray, *, method: str, radius_range_m: tuple[float, float], tol_m: float,
               rng: np.random.Generator | None = None, polish_points: np.ndarray | None = None) -> SphereFit:
    """Fit with `method` (hough, ransac or lsq); `polish_points` (all the fruit's points) serve the Hough polish."""
    if method == "hough":
        return fit_hough(points, radius_range_m=radius_range_m, tol_m=tol_m, rng=rng, polish_points=polish_points)
    if method == "ransac":
        return fit_ransac(points, radius_range_m=radius_range_m, tol_m=tol_m, rng=rng)
    if method == "lsq":
        return fit_lsq(points, radius_range_m=radius_range_m, tol_m=tol_m)
    raise ValueError(f"unknown sphere-fit method {method!r}; expected one of {', '.join(METHODS)}")
