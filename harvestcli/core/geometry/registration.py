"""Depth registration: depth measured by one camera, re-expressed in another camera's pixels.

`register_depth(depth_m, depth_intr, color_intr, T_color_depth)` back-projects every valid depth pixel with the
depth camera's intrinsics (metres, optical frame: x right, y down, z forward), moves it into the colour camera
with `T_color_depth` (maps depth-camera points into the colour camera) and projects it with the colour
intrinsics. Each depth pixel covers the colour pixels whose centres fall inside the projection of its square
(its corners at ±0.5 px, at its own depth), so a colour camera with finer pixels than the depth camera gets no
holes; where several depth pixels land on one colour pixel the nearest wins (a z-buffer). Colour pixels that
no depth reaches are 0. All in vectorised NumPy: the only loop is over the few pixel offsets of a splat.

Lens distortion: coefficients that are all zero (RealSense writes five zeros for its rectified depth and for a
colour stream under "Brown Conrady") are ignored, the camera is a pinhole. Non-zero coefficients are applied
with OpenCV: the forward models (`plumb_bob`, `rational_polynomial`, RealSense "Brown Conrady" and "Modified
Brown Conrady", the latter approximated by OpenCV's form) distort on projection (`cv2.projectPoints`) and are
inverted on back-projection (`cv2.undistortPoints`); RealSense's "Inverse Brown Conrady" maps distorted to
undistorted coordinates, so there the two roles swap. Other models with non-zero coefficients are refused.
"""

from __future__ import annotations

import numpy as np

from harvestcli.core.errors import GeometryError
from harvestcli.core.records import CameraIntrinsics

INTRINSICS_TOL_PX = 0.5  # two cameras whose fx, fy, cx, cy differ by no more than this (and same size) are one
MAX_SPLAT_PX = 4  # one depth pixel covers at most this many colour pixels across (oblique views, big ratios)
SPLAT_MARGIN_PX = 0.1  # each splat grows by this much on every side: neighbours' squares overlap, never gap

_FORWARD = {"plumb_bob", "rational_polynomial", "brown_conrady", "modified_brown_conrady", "radtan"}
_INVERSE = {"inverse_brown_conrady"}


def same_camera(a: CameraIntrinsics, b: CameraIntrinsics, *, tol_px: float = INTRINSICS_TOL_PX) -> bool:
    """True when `a` and `b` describe the same pixels: same size, fx/fy/cx/cy within `tol_px`."""
    if (a.width, a.height) != (b.width, b.height):
        return False
    return all(abs(getattr(a, k) - getattr(b, k)) <= tol_px for k in ("fx", "fy", "cx", "cy"))


def _model(intr: CameraIntrinsics) -> tuple[str, np.ndarray | None]:
    """(normalised model name, coefficients) or (name, None) when there is no distortion to apply."""
    name = intr.distortion_model.strip().lower().replace(" ", "_").replace("-", "_")
    coeffs = np.asarray(intr.distortion, dtype=np.float64)
    if coeffs.size == 0 or not np.any(coeffs):
        return name, None
    if name not in _FORWARD | _INVERSE:
        raise GeometryError(f"distortion model {intr.distortion_model!r} with non-zero coefficients is not "
                            "supported for depth registration (plumb_bob, rational_polynomial, Brown Conrady, "
                            "Inverse Brown Conrady)")
    return name, coeffs


def _apply_polynomial(x: np.ndarray, y: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion polynomial on normalised coordinates."""
    import cv2

    pts = np.stack([x, y, np.ones_like(x)], axis=-1).reshape(-1, 1, 3)
    out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), np.eye(3), coeffs)
    out = out.reshape(-1, 2)
    return out[:, 0], out[:, 1]


def _invert_polynomial(x: np.ndarray, y: np.ndarray, coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The normalised coordinates that OpenCV's polynomial maps onto (x, y) (its iterative inverse)."""
    import cv2

    pts = np.stack([x, y], axis=-1).reshape(-1, 1, 2)
    out = cv2.undistortPoints(pts, np.eye(3), coeffs).reshape(-1, 2)
    return out[:, 0], out[:, 1]


def normalized_from_pixels(u: np.ndarray, v: np.ndarray, intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (centres at integers) → undistorted normalised coordinates (x/z, y/z)."""
    x = (np.asarray(u, dtype=np.float64) - intr.cx) / intr.fx
    y = (np.asarray(v, dtype=np.float64) - intr.cy) / intr.fy
    name, coeffs = _model(intr)
    if coeffs is None or x.size == 0:
        return x, y
    if name in _INVERSE:
        return _apply_polynomial(x, y, coeffs)
    return _invert_polynomial(x, y, coeffs)


def pixels_from_normalized(x: np.ndarray, y: np.ndarray, intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted normalised coordinates → pixels (centres at integers)."""
    name, coeffs = _model(intr)
    if coeffs is not None and np.size(x):
        x, y = _invert_polynomial(x, y, coeffs) if name in _INVERSE else _apply_polynomial(x, y, coeffs)
    return intr.fx * np.asarray(x) + intr.cx, intr.fy * np.asarray(y) + intr.cy


def register_depth(depth_m: np.ndarray, depth_intr: CameraIntrinsics, color_intr: CameraIntrinsics,
                   T_color_depth: np.ndarray, *, max_splat_px: int = MAX_SPLAT_PX) -> np.ndarray:
    """(h, w) depth in metres from the depth camera → (H, W) float32 depth in metres in the colour camera's pixels
    (H, W = color_intr's size); 0 where no depth lands. Invalid input depth is 0 or NaN."""
    depth = np.asarray(depth_m)
    if depth.shape != (depth_intr.height, depth_intr.width):
        raise GeometryError(f"depth is {depth.shape[1]}x{depth.shape[0]} but its intrinsics are for "
                            f"{depth_intr.width}x{depth_intr.height}")
    T = np.asarray(T_color_depth, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    H, W = color_intr.height, color_intr.width
    valid = np.isfinite(depth) & (depth > 0)
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(np.float64)
    n = z.size
    out = np.full(H * W, np.inf)
    if n:
        # the pixel's centre and its four corners, all at the pixel's depth
        uu = np.concatenate([u, u - 0.5, u + 0.5, u - 0.5, u + 0.5]).astype(np.float64)
        vv = np.concatenate([v, v - 0.5, v - 0.5, v + 0.5, v + 0.5]).astype(np.float64)
        zz = np.tile(z, 5)
        x, y = normalized_from_pixels(uu, vv, depth_intr)
        p = np.stack([x * zz, y * zz, zz], axis=1) @ R.T + t
        zc = p[:, 2]
        ahead = zc > 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            pu, pv = pixels_from_normalized(np.where(ahead, p[:, 0] / zc, 0.0), np.where(ahead, p[:, 1] / zc, 0.0),
                                            color_intr)
        pu, pv = pu.reshape(5, n), pv.reshape(5, n)
        ok = ahead.reshape(5, n).all(axis=0)
        depth_c = zc[:n]
        # the colour pixel centres inside the bounding box [lo, hi) of the projected square (its corners' skew
        # and the margin make neighbours overlap rather than leave gaps); at least the one nearest its centre
        lo_u, hi_u = pu[1:].min(axis=0) - SPLAT_MARGIN_PX, pu[1:].max(axis=0) + SPLAT_MARGIN_PX
        lo_v, hi_v = pv[1:].min(axis=0) - SPLAT_MARGIN_PX, pv[1:].max(axis=0) + SPLAT_MARGIN_PX
        u0, u1 = np.ceil(lo_u), np.ceil(hi_u) - 1
        v0, v1 = np.ceil(lo_v), np.ceil(hi_v) - 1
        thin_u, thin_v = u1 < u0, v1 < v0
        u0 = np.where(thin_u, np.floor(pu[0] + 0.5), u0)
        v0 = np.where(thin_v, np.floor(pv[0] + 0.5), v0)
        nu = np.clip(np.where(thin_u, 1, u1 - u0 + 1), 1, max_splat_px)
        nv = np.clip(np.where(thin_v, 1, v1 - v0 + 1), 1, max_splat_px)
        ok &= np.isfinite(u0) & np.isfinite(v0) & (u0 + nu > 0) & (u0 < W) & (v0 + nv > 0) & (v0 < H)
        u0, v0, nu, nv, depth_c = (a[ok] for a in (u0, v0, nu, nv, depth_c))
        u0, v0, nu, nv = (a.astype(np.int64) for a in (u0, v0, nu, nv))
        for dv in range(int(nv.max(initial=0))):
            for du in range(int(nu.max(initial=0))):
                cu, cv = u0 + du, v0 + dv
                hit = (du < nu) & (dv < nv) & (cu >= 0) & (cu < W) & (cv >= 0) & (cv < H)
                np.minimum.at(out, cv[hit] * W + cu[hit], depth_c[hit])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(H, W).astype(np.float32)


__all__ = ["INTRINSICS_TOL_PX", "normalized_from_pixels", "pixels_from_normalized", "register_depth", "same_camera"]
