"""Sphere fits to the visible points of a fruit: the 3D sphere Hough transform (SPEC §4) and two baselines.

- `fit_hough`: the centre search space is a grid placed behind the visible surface along the viewing ray
  through the cloud's median point (laterally ±1.1 r_max, along the ray from -0.25 r_max to 1.25 r_max); every
  point votes, for every candidate centre, for the radius bins around its distance to it when that distance lies
  in the apple radius range and the point faces the camera on that sphere (a visible point lies on the near
  side of its fruit: the centre is farther along the point's ray than the point, within the shell tolerance).
  Votes are soft (linear in the distance between bin centres, summed over a window: a trapezoid kernel of
  half-width `tol`), so the accumulator has a unique peak instead of plateaus. Coarse to fine: the best
  few coarse cells (r_max / 5) are refined on a grid twice as fine until `final_step_m`; the best cell gives
  centre and radius. Vectorised: one float32 matrix product and one `bincount` per block of centres, no loop
  over points. Then the polish (`polish="ray"`, the default; `polish.ray_polish`): the robust maximum-likelihood
  sphere under the depth sensor's noise, started from the Hough cell — Levenberg-Marquardt on the Huber loss
  of each point's depth residual along its viewing ray, scaled by the depth noise sigma(z) (a RealSense's error
  acts along the ray and grows with z²; a radial, geometric fit to such points is biased towards smaller and
  nearer spheres once sigma nears the cap's sag), the radius kept in the apple range. The Hough cell decides
  the basin (which points are fruit, which sphere a small patch belongs to); the polish gives the precision.
  `polish="radial"` is the earlier Gauss-Newton on the radial residuals of the Hough shell's points.
- `fit_ransac`: RANSAC sphere: batches of 4-point exact spheres (radius in range), most inliers within
  `tol`, refined by least squares on the inliers.
- `fit_lsq`: the plain algebraic least-squares sphere (|p|² = 2 c·p + r² - |c|²) on all points, unconstrained.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from harvestcli.core.errors import GeometryError
from harvestcli.core.fruits.polish import depth_sigma, radial_polish, ray_polish

METHODS = ("hough", "ransac", "lsq")
POLISH_MODES = ("ray", "radial", "none")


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


@functools.lru_cache(maxsize=8)
def _coarse_grid(r_max: float) -> np.ndarray:
    """The coarse centre cells in the median ray's frame: a cylinder of radius 1.1 r_max about the ray, from
    0.25 r_max in front of the median point to 1.25 r_max behind it, cells r_max / 5 (read-only)."""
    step = r_max / 5.0
    lo = np.array([-1.1 * r_max, -1.1 * r_max, -0.25 * r_max])
    hi = np.array([1.1 * r_max, 1.1 * r_max, 1.25 * r_max])
    centres = _grid(lo, hi, step)
    centres = centres[np.hypot(centres[:, 0], centres[:, 1]) <= 1.1 * r_max + 1e-9]
    centres.flags.writeable = False
    return centres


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
    nb = int(math.ceil((r_max - r_min) / h)) + 1
    width = nb + 2
    G, N = len(centres), len(q)
    inv_h2 = 1.0 / (h * h)
    qm2 = ((-2.0 * inv_h2) * q).T.astype(np.float32)
    qq = ((q * q).sum(axis=1) * inv_h2).astype(np.float32)
    r32 = np.ascontiguousarray(rays.T, dtype=np.float32)
    lim = (along - tol).astype(np.float32)
    c32 = np.ascontiguousarray(centres, dtype=np.float32)
    cc = ((centres * centres).sum(axis=1) * inv_h2).astype(np.float32)
    block = max(1, 32768 // max(N, 1))
    votes = np.empty(G)
    radii = np.empty(G)
    off = np.float32(1.0 - r_min / h)
    big = float(2 ** 20)  # weight = valid·(big + w1): one bincount gives the count and the sum of w1
    for s in range(0, G, block):
        c = c32[s:s + block]
        g = len(c)
        f = c @ qm2
        f += qq
        f += cc[s:s + g, None]
        np.maximum(f, 0.0, out=f)
        np.sqrt(f, out=f)
        f += off  # (d - r_min) / h + 1: the bin coordinate, guard bin first
        valid = (f >= 0.0) & (f < nb + 1.0)
        valid &= (c @ r32) >= lim
        np.clip(f, 0.0, nb + 1.0, out=f)
        k0f = np.floor(f)
        f -= k0f  # w1, the share of the upper bin
        w = np.add(f, big, dtype=np.float64)
        w *= valid
        idx = k0f.astype(np.intp)
        idx += (np.arange(g, dtype=np.intp) * width)[:, None]
        acc = np.bincount(idx.ravel(), weights=w.ravel(), minlength=g * width)
        acc = acc[:g * width].reshape(g, width)
        count = np.floor(acc * (1.0 / big))
        sw1 = acc - big * count
        soft = count - sw1
        soft[:, 1:] += sw1[:, :-1]
        win = soft[:, :-2] + soft[:, 1:-1] + soft[:, 2:]
        best = np.argmax(win, axis=1)
        votes[s:s + g] = win[np.arange(g), best]
        radii[s:s + g] = r_min + best * h
    return votes, radii


def fit_hough(points: np.ndarray, *, radius_range_m: tuple[float, float], tol_m: float, top_k: int = 3,
              final_step_m: float = 0.005, coarse_points: int = 64, fine_points: int = 128,
              polish_points: np.ndarray | None = None, lateral_prior: float = 0.05,
              rng: np.random.Generator | None = None, polish: str = "ray", sigma_at_1m_m: float = 0.008,
              quant_m: float = 0.001, inside_rays: np.ndarray | None = None,
              outside_rays: np.ndarray | None = None, pixel_rad: float = 0.5 / 615.0) -> SphereFit:
    """3D sphere Hough transform, coarse to fine (see the module docstring), then the polish.

    `lateral_prior`: votes are scaled by `1 - lateral_prior·(s / r_max)²`, s the centre's distance from the
    median point's viewing ray, so that among spheres the points fit about equally well (a small patch seen
    through a gap in the leaves fits many) the one behind the patch wins.

    `tol_m`: the shell half-thickness at the finest level (about 2 sigma of the depth noise); level cells of
    `step` use `max(tol_m, 0.9 step)`. The coarse grid has cells of r_max/5 (`coarse_points` points vote); each
    level halves the cell around the best `top_k` (then the best) cell until `final_step_m` (`fine_points`
    vote). `polish`: "ray" (`ray_polish` with the depth noise `depth_sigma(z, sigma_at_1m_m, quant_m)` and
    the silhouette rays `inside_rays` / `outside_rays` when given),
    "radial" (`polish.radial_polish`: Gauss-Newton on the radial residuals of the points within `tol_m` of the cell's
    sphere) or "none", on `polish_points` (default: `points`).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 4:
        raise GeometryError(f"a sphere needs at least 4 points, got {len(p)}")
    r_min, r_max = radius_range_m
    rng = rng or np.random.default_rng(0)
    m = np.median(p, axis=0)
    B = _basis(m)  # rows e1, e2, viewing ray
    q = (p - m) @ B.T  # local frame: the viewing ray of the median is the third axis
    rays = (p / np.linalg.norm(p, axis=1)[:, None]) @ B.T
    along = np.einsum("ij,ij->i", q, rays)

    def pick(n: int) -> np.ndarray:
        return np.sort(rng.choice(len(q), size=n, replace=False)) if len(q) > n else np.arange(len(q))

    step = r_max / 5.0
    centres = _coarse_grid(r_max)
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
    if polish == "radial":
        center, radius = radial_polish(pp, center, radius, tol_m=tol_m, r_min=r_min, r_max=r_max)
    elif polish == "ray":
        center, radius = ray_polish(pp, center, radius, sigma_m=depth_sigma(pp[:, 2], sigma_at_1m_m, quant_m),
                                    r_min=r_min, r_max=r_max, inside_rays=inside_rays, outside_rays=outside_rays,
                                    pixel_rad=pixel_rad)
    return SphereFit(center=center, radius=radius, votes=shell_count(pp, center, radius, tol_m))


def _prior(local_centres: np.ndarray, r_max: float, weight: float) -> np.ndarray:
    s2 = (local_centres[:, 0] ** 2 + local_centres[:, 1] ** 2) / (r_max * r_max)
    return 1.0 - weight * np.minimum(s2, 4.0)


def _algebraic(q: np.ndarray) -> tuple[np.ndarray, float] | None:
    A = np.hstack([2.0 * q, np.ones((len(q), 1))])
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
    P = q[idx]  # (K, 4, 3)
    A = np.concatenate([2.0 * P, np.ones((iterations, 4, 1))], axis=2)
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
               rng: np.random.Generator | None = None, polish: str = "ray", sigma_at_1m_m: float = 0.008,
               quant_m: float = 0.001, inside_rays: np.ndarray | None = None,
               outside_rays: np.ndarray | None = None, pixel_rad: float = 0.5 / 615.0) -> SphereFit:
    """Fit with `method` (hough, ransac or lsq); `polish`, `sigma_at_1m_m`, `quant_m` and the silhouette rays
    serve the Hough polish (the baselines stay plain)."""
    if method == "hough":
        return fit_hough(points, radius_range_m=radius_range_m, tol_m=tol_m, rng=rng, polish=polish,
                         sigma_at_1m_m=sigma_at_1m_m, quant_m=quant_m, inside_rays=inside_rays,
                         outside_rays=outside_rays, pixel_rad=pixel_rad)
    if method == "ransac":
        return fit_ransac(points, radius_range_m=radius_range_m, tol_m=tol_m, rng=rng)
    if method == "lsq":
        return fit_lsq(points, radius_range_m=radius_range_m, tol_m=tol_m)
    raise ValueError(f"unknown sphere-fit method {method!r}; expected one of {', '.join(METHODS)}")
