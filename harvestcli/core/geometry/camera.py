"""Pinhole projection in the camera optical frame (x right, y down, z forward), metres and pixels."""

from __future__ import annotations

import numpy as np

from harvestcli.core.records import CameraIntrinsics


def deproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Pixel coordinates (u right, v down; pixel centres at integers) and depth z (m) → (N, 3) points."""
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (u - intrinsics.cx) / intrinsics.fx * z
    y = (v - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=-1)


def points_from_depth(
    depth_m: np.ndarray, intrinsics: CameraIntrinsics, *, mask: np.ndarray | None = None,
    min_depth_m: float = 1e-3, max_depth_m: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Valid depth pixels (inside `mask` if given) → ((N, 3) camera-frame points, (N, 2) int pixel (v, u))."""
    valid = np.isfinite(depth_m) & (depth_m > min_depth_m) & (depth_m < max_depth_m)
    if mask is not None:
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    points = deproject_pixels(u, v, depth_m[v, u], intrinsics)
    return points, np.stack([v, u], axis=1)


def project_points(points: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """(N, 3) camera-frame points → (N, 2) pixel (u, v); points at z <= 0 give NaN."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(z > 0, intrinsics.fx * p[:, 0] / z + intrinsics.cx, np.nan)
        v = np.where(z > 0, intrinsics.fy * p[:, 1] / z + intrinsics.cy, np.nan)
    return np.stack([u, v], axis=1)


def pixel_rays(intrinsics: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) unit viewing rays through every pixel centre."""
    u, v = np.meshgrid(np.arange(intrinsics.width), np.arange(intrinsics.height))
    d = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u, float)], -1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)
