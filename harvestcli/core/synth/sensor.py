"""A RealSense-D435-like depth sensor applied to the exact depth of a rendered view.

- noise: sigma(z) = SIGMA_AT_1M * z**2 (2 mm at 0.5 m), 70 % per pixel, 30 % spatially smooth;
- invalid (0) pixels: at depth discontinuities (edges between objects, widened by a pixel at random), on dark
  and on specular spots, a sprinkle of random dropouts, and everything nearer than MIN_RANGE_M or beyond MAX_RANGE_M;
- quantised to whole millimetres (what a uint16 PNG holds).
"""

from __future__ import annotations

import numpy as np

from harvestcli.core.synth.config import MAX_RANGE_M, MIN_RANGE_M

SIGMA_AT_1M = 0.008  # metres of noise at 1 m; sigma(z) = SIGMA_AT_1M * z**2 → 2 mm at 0.5 m


def depth_sigma_m(z: np.ndarray | float) -> np.ndarray | float:
    """The noise standard deviation (metres) at depth z (metres)."""
    return SIGMA_AT_1M * np.square(z)


def sense_depth(z_true: np.ndarray, color: np.ndarray, specular: np.ndarray, *, rng: np.random.Generator,
                max_range_m: float = MAX_RANGE_M) -> np.ndarray:
    """Exact depth (inf = nothing) → uint16 millimetres as the camera would report it, 0 = invalid."""
    import cv2

    H, W = z_true.shape
    z = np.where(np.isfinite(z_true), z_true, 0.0).astype(np.float32)
    valid = (z >= MIN_RANGE_M) & (z <= max_range_m)
    smooth = cv2.resize(rng.standard_normal(size=(max(2, H // 8), max(2, W // 8)), dtype=np.float32), (W, H),
                        interpolation=cv2.INTER_LINEAR)
    smooth /= max(float(smooth.std()), 1e-6)
    noise = 0.84 * rng.standard_normal(size=(H, W), dtype=np.float32) + 0.55 * smooth  # unit variance overall
    zn = z + depth_sigma_m(z) * noise
    # discontinuities: the 3x3 depth range exceeds a few centimetres
    zfar = np.where(valid | (z == 0), np.where(z > 0, z, 10.0), 10.0).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    jump = (cv2.dilate(zfar, kernel) - cv2.erode(zfar, kernel)) > (0.025 + 0.02 * zfar)
    widen = cv2.dilate(jump.astype(np.uint8), np.ones((1, 3), np.uint8)).astype(bool)
    edge = jump | (widen & (rng.random((H, W)) < 0.5))
    edge &= rng.random((H, W)) < 0.85
    lum = color.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    dark = (lum < 22.0) & (rng.random((H, W)) < 0.7)
    shiny = specular > 0.3
    drop = rng.random((H, W)) < 0.002
    ok = valid & ~edge & ~dark & ~shiny & ~drop
    mm = np.rint(np.where(ok, zn, 0.0) * 1000.0)
    mm[(mm <= 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)
