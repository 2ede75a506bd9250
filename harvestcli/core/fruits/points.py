"""A fruit's points: mask ∩ valid depth → camera-frame points, denoising (SPEC §4) and voxel down-sampling."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harvestcli.core.geometry.camera import points_from_depth
from harvestcli.core.records import CameraIntrinsics


def instance_pixels(depth_m: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray, *,
                    box_xywh: tuple[float, float, float, float] | None = None,
                    max_depth_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """The mask's pixels: ((N, 3) camera-frame points of those with valid depth (0/NaN/inf are invalid),
    (M, 3) unit viewing rays of those without).

    `box_xywh` (the annotation's box, grown by 2 px) only narrows the pixels looked at when the mask lies in it.
    """
    H, W = depth_m.shape
    x0, y0, x1, y1 = 0, 0, W, H
    if box_xywh is not None:
        x, y, w, h = box_xywh
        bx0, by0 = max(int(np.floor(x)) - 2, 0), max(int(np.floor(y)) - 2, 0)
        bx1, by1 = min(int(np.ceil(x + w)) + 2, W), min(int(np.ceil(y + h)) + 2, H)
        if bx1 > bx0 and by1 > by0 and mask[by0:by1, bx0:bx1].sum() == mask.sum():
            x0, y0, x1, y1 = bx0, by0, bx1, by1
    m = mask[y0:y1, x0:x1].astype(bool)
    z = depth_m[y0:y1, x0:x1]
    valid = np.isfinite(z) & (z > 1e-3) & (z < max_depth_m)
    v, u = np.nonzero(m & valid)
    k = intrinsics
    zz = z[v, u].astype(np.float64)
    pts = np.stack([(u + x0 - k.cx) / k.fx * zz, (v + y0 - k.cy) / k.fy * zz, zz], axis=1)
    v, u = np.nonzero(m & ~valid)
    rays = np.stack([(u + x0 - k.cx) / k.fx, (v + y0 - k.cy) / k.fy, np.ones(len(u))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return pts, rays


def instance_points(depth_m: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray, *,
                    box_xywh: tuple[float, float, float, float] | None = None,
                    max_depth_m: float = np.inf) -> np.ndarray:
    """(N, 3) camera-frame points of the mask's pixels that hold valid depth (`geometry.camera.points_from_depth`)."""
    pts, _ = points_from_depth(depth_m, intrinsics, mask=mask, max_depth_m=max_depth_m)
    del box_xywh
    return pts


def background_rays(depth_m: np.ndarray, intrinsics: CameraIntrinsics, mask: np.ndarray, *,
                    box_xywh: tuple[float, float, float, float] | None = None, behind_m: float = 0.03,
                    window_px: int = 7) -> np.ndarray:
    """(K, 3) unit viewing rays of the pixels bordering the mask (8-neighbours outside it) that see background:
    the valid depths outside the mask within `window_px` of the pixel lie, on average, more than `behind_m`
    beyond the mask's median depth, and the pixel's own depth (when valid) is not nearer than that. There the
    mask's outline is the fruit's silhouette; next to a nearer occluder (a leaf in front, another fruit) or
    where nothing is known (no valid depth around, the image border) it is not, and no ray is returned.
    `box_xywh` narrows the work to the box grown by the window, when the mask lies in it."""
    import cv2

    H, W = depth_m.shape
    grow = window_px // 2 + 2
    x0, y0, x1, y1 = 0, 0, W, H
    if box_xywh is not None:
        x, y, w, h = box_xywh
        bx0, by0 = max(int(np.floor(x)) - grow, 0), max(int(np.floor(y)) - grow, 0)
        bx1, by1 = min(int(np.ceil(x + w)) + grow, W), min(int(np.ceil(y + h)) + grow, H)
        if bx1 > bx0 and by1 > by0 and mask[by0:by1, bx0:bx1].sum() == mask.sum():
            x0, y0, x1, y1 = bx0, by0, bx1, by1
    m = mask[y0:y1, x0:x1].astype(bool)
    z = np.nan_to_num(np.asarray(depth_m[y0:y1, x0:x1], dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    valid = z > 1e-3
    inside = m & valid
    if not inside.any():
        return np.zeros((0, 3))
    z_ref = float(np.median(z[inside]))
    out = (valid & ~m).astype(np.float32)
    k = (window_px, window_px)
    num = cv2.boxFilter(z * out, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(out, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    ring = cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT,
                      borderValue=0).astype(bool) & ~m
    far = z_ref + behind_m
    bg = ring & (den > 0) & (num > far * den) & ~(valid & (z < far))
    v, u = np.nonzero(bg)
    kk = intrinsics
    rays = np.stack([(u + x0 - kk.cx) / kk.fx, (v + y0 - kk.cy) / kk.fy, np.ones(len(u))], axis=1)
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _shifted(k: CameraIntrinsics, x0: int, y0: int, w: int, h: int) -> CameraIntrinsics:
    return CameraIntrinsics(fx=k.fx, fy=k.fy, cx=k.cx - x0, cy=k.cy - y0, width=w, height=h)


@dataclass(frozen=True)
class Denoised:
    """The inlier points, or the reason the fruit is rejected (points then holds what was left)."""

    points: np.ndarray
    reason: str = ""
    extent_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def ok(self) -> bool:
        return not self.reason


STATS_POINTS = 4096  # medians and percentiles of larger clouds are taken on an evenly strided subset of this size


def _thinned(p: np.ndarray) -> np.ndarray:
    """Every k-th point, k chosen so that at most about STATS_POINTS remain (the rows come in image order)."""
    k = -(-len(p) // STATS_POINTS)
    return p[::k] if k > 1 else p


def denoise(points: np.ndarray, *, inlier_radius_m: float, min_points: int, max_aspect: float) -> Denoised:
    """SPEC §4: keep the points within `inlier_radius_m` (Euclidean) of the cloud's centre (the per-axis median,
    robust to the background a loose mask takes in), recentred once on the kept points; reject fruits with fewer
    than `min_points` or badly unbalanced extent.

    The centre and the extent of clouds above STATS_POINTS points are taken on an evenly strided subset.
    The extent is the 2nd–98th percentile range along X, Y and Z. "Unbalanced": the larger lateral (X/Y) extent
    is more than `max_aspect` times the smaller (a thin strip: the sliver of a hidden fruit or a branch), or the
    Z extent is more than `max_aspect` times the larger lateral one (a streak of flying pixels along a ray);
    a visible cap of a sphere is never either.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < min_points:
        return Denoised(p, f"too few points: {len(p)} with valid depth < {min_points}")
    keep = np.ones(len(p), dtype=bool)
    r2 = inlier_radius_m**2
    for _ in range(2):
        centre = np.median(_thinned(p[keep] if not keep.all() else p), axis=0)
        d = p - centre
        keep = np.einsum("ij,ij->i", d, d) <= r2
        if np.count_nonzero(keep) < min_points:
            break
    p = p[keep]
    if len(p) < min_points:
        return Denoised(p, f"too few points: {len(p)} within {inlier_radius_m:.3f} m of the centre < {min_points}")
    lo, hi = np.percentile(_thinned(p), [2.0, 98.0], axis=0)
    ex, ey, ez = (float(v) for v in hi - lo)
    extent = (ex, ey, ez)
    lateral_min, lateral_max = min(ex, ey), max(ex, ey)
    floor = 1e-4  # 0.1 mm: a single row of pixels still has some width
    if lateral_max > max_aspect * max(lateral_min, floor):
        return Denoised(p, f"unbalanced extent: x {ex:.3f} m, y {ey:.3f} m (ratio {lateral_max / max(lateral_min, floor):.1f} "
                        f"> {max_aspect:g})", extent)
    if ez > max_aspect * max(lateral_max, floor):
        return Denoised(p, f"unbalanced extent: z {ez:.3f} m against x {ex:.3f} m, y {ey:.3f} m "
                        f"(ratio {ez / max(lateral_max, floor):.1f} > {max_aspect:g})", extent)
    return Denoised(p, "", extent)


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel (the centroid of its points), voxels of `voxel_m` aligned at multiples of it;
    in order of the voxels' first points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or voxel_m <= 0:
        return p.copy()
    idx = np.floor(p / voxel_m).astype(np.int64)
    idx -= idx.min(axis=0)
    dims = idx.max(axis=0) + 1
    flat = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    order = np.argsort(flat)
    fs = flat[order]
    change = np.empty(len(fs), dtype=bool)
    change[0] = True
    np.not_equal(fs[1:], fs[:-1], out=change[1:])
    starts = np.flatnonzero(change)
    inverse = np.empty(len(p), dtype=np.intp)
    inverse[order] = np.cumsum(change) - 1
    n = len(starts)
    counts = np.diff(np.append(starts, len(p)))
    out = np.stack([np.bincount(inverse, weights=p[:, k], minlength=n) for k in range(3)], axis=1) / counts[:, None]
    first = np.minimum.reduceat(order, starts)  # each voxel's first point
    return out[np.argsort(first)]
