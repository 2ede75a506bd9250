"""Grasp orientation of a fitted fruit (SPEC §4 model-fruits): approach axis, (θ, φ), the ±π/3 limit, T_camera_fruit.

Conventions (the same as `core.synth.truth`, so predictions and synthetic ground truth compare angle for angle):

- the approach axis `a` is the unit vector from C_Q, the centroid of the fruit's points mapped onto the fitted
  sphere, through the centre; for an unoccluded apple straight ahead it is the camera's +z;
- `T_camera_fruit = [[Rz(θ)·Ry(φ), centre], [0 0 0 1]]`, so its third column is
  `a = (cos θ sin φ, sin θ sin φ, cos φ)`;
- (θ, φ) are taken with θ ∈ (-π/2, π/2] and φ *signed*:
  `θ = atan(a_y / a_x)` (0 when a_x = a_y = 0, π/2 when a_x = 0 < |a_y|), `φ = atan2(a_x cos θ + a_y sin θ, a_z)`.
  Every axis has exactly one such pair, both are 0 for +z and both are small for near-frontal axes.
  This is `geometry.transforms.angles_from_axis`, which synth's ground truth uses too.

Limits (`clamp`). The default, "cone", keeps the approach axis within π/3 of the camera's +z: in this convention
that is |φ| <= π/3 with θ free, the reading of the SPEC's "clamp θ, φ to ±π/3" that constrains how far the
gripper tilts away from the viewing direction. θ here is the azimuth of the tilt (mod π), so limiting it as
well would forbid tilting towards ±y, which every fruit above or below the image centre needs: on synthetic
ground truth at 0.3–0.5 m that moved 44% of the true axes and capped orientation accuracy at about 0.78.
"angles" keeps that literal reading for those who want it, applied as a projection: the allowed axes are
`S = {a(θ, φ) : |θ| <= L, |φ| <= L}` (L = π/3; a 60° cone about +z, less the two wedges of azimuth within 30° of
±y, where only tilts below the cone edge with |θ| <= L are reachable), and an axis outside S is replaced by the
allowed axis at the smallest angle from it, which lies on S's boundary: a meridian arc θ = ±L, |φ| <= L, or
a rim arc |φ| = L, |θ| <= L. Clamping θ and φ one at a time is not that point (for a = 20° tilt towards +y it
moves the axis 10.1° instead of 9.8°, and up to tens of degrees for strong tilts).
"""

from __future__ import annotations

import math

import numpy as np

from harvestcli.core.errors import GeometryError
from harvestcli.core.geometry.transforms import rotation_from_angles, transform_from

MAX_ANGLE_RAD = math.pi / 3
CLAMP_MODES = ("angles", "cone", "none")


def surface_from_rays(rays: np.ndarray, center: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Where unit viewing rays (N, 3) from the camera meet the sphere: the near intersection, or for a ray that
    misses, the sphere's point nearest to the ray (on its silhouette). Returns ((N, 3) points, (N,) miss distance,
    0 for rays that hit)."""
    u = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(center, dtype=np.float64)
    t0 = u @ c  # the ray's point nearest to the centre
    closest = t0[:, None] * u
    off = closest - c
    dist = np.linalg.norm(off, axis=1)
    hit = dist <= radius
    t = t0 - np.sqrt(np.maximum(radius * radius - dist * dist, 0.0))
    pts = np.where(hit[:, None], t[:, None] * u, c + radius * off / np.maximum(dist, 1e-12)[:, None])
    return pts, np.where(hit, 0.0, dist - radius)


MAP_MODES = ("ray", "radial")


def _mapped_sum(points: np.ndarray, rays: np.ndarray | None, c: np.ndarray, radius: float, *, mode: str,
                max_miss_m: float) -> tuple[np.ndarray, int]:
    """(Σ (q - c), count) over the mapped points q (see `approach_axis`)."""
    total, count = np.zeros(3), 0
    if mode == "radial" and len(points):
        d = points - c
        n = np.sqrt(np.einsum("ij,ij->i", d, d))
        keep = n > 1e-12
        total = total + radius * (d[keep] / n[keep, None]).sum(axis=0)
        count += int(np.count_nonzero(keep))
    elif len(points):
        u = points / np.linalg.norm(points, axis=1, keepdims=True)
        rays = u if rays is None or not len(rays) else np.concatenate([u, rays])
    if rays is not None and len(rays):
        on_sphere, miss = surface_from_rays(rays, c, radius)
        near = miss <= max_miss_m
        total = total + (on_sphere[near] - c).sum(axis=0)
        count += int(np.count_nonzero(near))
    return total, count


def approach_axis(points: np.ndarray, center: np.ndarray, radius: float, *, rays: np.ndarray | None = None,
                  max_miss_m: float = 0.0, map_points: str = "ray") -> np.ndarray:
    """Unit vector from C_Q through `center`; C_Q is the centroid of the fruit's pixels mapped onto the fitted
    sphere. `points` (N, 3) are the pixels with depth, `rays` (M, 3) the unit viewing rays of mask pixels
    without depth; each pixel weighs the same, as in the ground truth of `core.synth` (so depth drop-outs at
    edges and specular spots do not pull the axis).

    `map_points`: "ray" (default) maps every pixel, with or without depth, to where its viewing ray meets the
    sphere, the noise-free counterpart of the surface point it saw (the depth noise acts along the ray; mapped
    radially, a noisy point lands beside its true place, by up to the noise itself near the silhouette);
    "radial" maps the points with depth radially (spherical angles about the centre, radius r) and only the
    rays without depth by intersection. Rays that miss the sphere by more than `max_miss_m` are left out (a
    miss within it maps to the nearest silhouette point); when every ray misses, the points map radially."""
    if map_points not in MAP_MODES:
        raise ValueError(f"map_points must be one of {', '.join(MAP_MODES)}, got {map_points!r}")
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(center, dtype=np.float64)
    r_ = None if rays is None else np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    total, count = _mapped_sum(p, r_, c, radius, mode=map_points, max_miss_m=max_miss_m)
    if count == 0 and map_points == "ray":
        total, count = _mapped_sum(p, None, c, radius, mode="radial", max_miss_m=max_miss_m)
    if count == 0:
        raise GeometryError("no points off the sphere's centre to orient the fruit by")
    axis = -total / count  # c - C_Q
    norm = float(np.linalg.norm(axis))
    if norm < 1e-9 * max(radius, 1e-9):  # the points surround the centre: no side to approach from
        return np.array([0.0, 0.0, 1.0])
    return axis / norm


def angles_from_approach(axis: np.ndarray) -> tuple[float, float]:
    """(θ, φ) with Rz(θ)·Ry(φ)·ẑ = axis, θ ∈ (-π/2, π/2], φ signed (see the module docstring)."""
    ax, ay, az = (float(v) for v in np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis))
    if math.hypot(ax, ay) < 1e-9:  # along ±z: θ is undefined, reported as 0
        theta = 0.0
    elif abs(ax) < 1e-12:
        theta = math.pi / 2
    else:
        theta = math.atan(ay / ax)
    phi = math.atan2(ax * math.cos(theta) + ay * math.sin(theta), az)
    return theta, phi


def axis_from_angles(theta_rad: float, phi_rad: float) -> np.ndarray:
    """Third column of Rz(θ)·Ry(φ)."""
    return np.array([math.cos(theta_rad) * math.sin(phi_rad), math.sin(theta_rad) * math.sin(phi_rad),
                     math.cos(phi_rad)])


def is_allowed(theta_rad: float, phi_rad: float, *, limit_rad: float = MAX_ANGLE_RAD) -> bool:
    eps = 1e-12
    return abs(phi_rad) <= limit_rad + eps and (abs(theta_rad) <= limit_rad + eps or abs(phi_rad) < 1e-12)


def clamp_axis(axis: np.ndarray, *, limit_rad: float = MAX_ANGLE_RAD) -> tuple[np.ndarray, bool]:
    """(the allowed axis nearest to `axis`, whether it moved): the projection onto S described above."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    theta, phi = angles_from_approach(a)
    if is_allowed(theta, phi, limit_rad=limit_rad):
        return a, False
    L = float(limit_rad)
    z = np.array([0.0, 0.0, 1.0])
    candidates = []
    for tb in (-L, L):  # meridian arcs θ = ±L, φ ∈ [-L, L]: the great circle through +z and m
        m = np.array([math.cos(tb), math.sin(tb), 0.0])
        best = math.atan2(float(a @ m), float(a @ z))
        for ph in (min(max(best, -L), L), -L, L):
            candidates.append(math.cos(ph) * z + math.sin(ph) * m)
    psi = math.atan2(float(a[1]), float(a[0]))  # azimuth of the axis
    for offset in (0.0, math.pi):  # rim arcs: polar angle L, azimuth within L of 0 (φ = +L) or of π (φ = -L)
        rel = math.remainder(psi - offset, 2 * math.pi)
        az = offset + min(max(rel, -L), L)
        candidates.append(np.array([math.sin(L) * math.cos(az), math.sin(L) * math.sin(az), math.cos(L)]))
    cand = np.array(candidates)
    best_axis = cand[int(np.argmax(cand @ a))]
    return best_axis / np.linalg.norm(best_axis), True


def clamp_angles(theta_rad: float, phi_rad: float, *, limit_rad: float = MAX_ANGLE_RAD) -> tuple[float, float]:
    """(θ, φ) of the nearest allowed axis; both within ±limit."""
    axis, moved = clamp_axis(axis_from_angles(theta_rad, phi_rad), limit_rad=limit_rad)
    if not moved:
        return theta_rad, phi_rad
    t, p = angles_from_approach(axis)
    return min(max(t, -limit_rad), limit_rad), min(max(p, -limit_rad), limit_rad)


def clamp_cone(axis: np.ndarray, *, limit_rad: float = MAX_ANGLE_RAD) -> tuple[np.ndarray, bool]:
    """The nearest axis within `limit_rad` of +z (same azimuth), and whether it moved."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    tilt = math.acos(min(max(float(a[2]), -1.0), 1.0))
    if tilt <= limit_rad:
        return a, False
    psi = math.atan2(float(a[1]), float(a[0])) if math.hypot(a[0], a[1]) > 1e-12 else 0.0
    return np.array([math.sin(limit_rad) * math.cos(psi), math.sin(limit_rad) * math.sin(psi), math.cos(limit_rad)]), True


def fruit_pose(center: np.ndarray, axis: np.ndarray, *, clamp: str = "cone",
               limit_rad: float = MAX_ANGLE_RAD) -> tuple[float, float, np.ndarray, bool]:
    """(θ, φ, T_camera_fruit (4, 4), clamped): the pose of a fruit with `center` and approach `axis`.

    `clamp`: "angles" (the SPEC's limit, `clamp_axis`), "cone" (`clamp_cone`: only the tilt is limited, θ is
    free) or "none"."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    moved = False
    if clamp == "angles":
        a, moved = clamp_axis(a, limit_rad=limit_rad)
    elif clamp == "cone":
        a, moved = clamp_cone(a, limit_rad=limit_rad)
    elif clamp != "none":
        raise ValueError(f"clamp must be one of {', '.join(CLAMP_MODES)}, got {clamp!r}")
    theta, phi = angles_from_approach(a)
    if clamp == "angles":
        theta, phi = min(max(theta, -limit_rad), limit_rad), min(max(phi, -limit_rad), limit_rad)
    T = transform_from(rotation_from_angles(theta, phi), center)
    return theta, phi, T, moved
