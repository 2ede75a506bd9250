"""Dense per-pixel neighbourhood features on an image pyramid: colour coherence vector + HOG.

Every pixel of a pyramid level gets one feature vector describing the `window_px` x `window_px` neighbourhood
around it (in that level's pixels; the default 6 is the thesis's 48x48 neighbourhood at the 1/8 level, 24x24 at
1/4 and 96x96 at 1/16 in full-resolution pixels). Everything is computed with whole-image OpenCV filters, no
Python loop per pixel:

- colour coherence vector (Pass et al. 1996) made local: pixels are quantised into `N_COLOURS` HSV colours
  (12 hues of 30 degrees, red centred, plus dark / grey / bright for unsaturated pixels); a pixel is
  *coherent* when its same-colour 8-connected region holds at least `window_px**2` pixels. The feature is,
  per colour, the fraction of the window's pixels that are coherent and incoherent of that colour
  (2 * N_COLOURS values).
- HOG of the window: gradient magnitude voted into 9 unsigned orientation bins (linear interpolation between
  bins), averaged over the window (box filter) and L2-normalised (+0.05, so flat regions stay near zero), plus log(1 + mean gradient magnitude) so the
  contrast that normalisation removes is kept (10 values).
"""

from __future__ import annotations

import numpy as np

LEVEL_SCALES: tuple[int, ...] = (4, 8, 16)  # the pyramid: 1/4, 1/8, 1/16 of the input
N_HUES = 12
N_COLOURS = N_HUES + 3
N_ORIENT = 9
FEATURE_DIM = 2 * N_COLOURS + N_ORIENT + 1


def pyramid(image_rgb: np.ndarray, scales: tuple[int, ...] = LEVEL_SCALES) -> list[np.ndarray]:
    """The image at 1/s for each s (power-of-two scales by repeated cv2.pyrDown, others by area resizing)."""
    import cv2

    out = []
    current, current_scale = image_rgb, 1
    for s in scales:
        while current_scale * 2 <= s and s % (current_scale * 2) == 0:
            current = cv2.pyrDown(current)
            current_scale *= 2
        if current_scale != s:
            h, w = image_rgb.shape[:2]
            out.append(cv2.resize(image_rgb, (max(1, round(w / s)), max(1, round(h / s))), interpolation=cv2.INTER_AREA))
        else:
            out.append(current)
    return out


def colour_bins(level_rgb: np.ndarray) -> np.ndarray:
    """(H, W) int32 colour index in [0, N_COLOURS): 12 hue bins for saturated pixels, then dark, grey, bright."""
    import cv2

    hsv = cv2.cvtColor(level_rgb, cv2.COLOR_RGB2HSV)
    h = hsv[..., 0].astype(np.int32)  # 0..179, 2 degrees per unit
    s = hsv[..., 1]
    v = hsv[..., 2]
    bins = ((h + 7) // 15) % N_HUES  # 30-degree hue bins, red (0) centred on bin 0
    achromatic = (s < 48) | (v < 40)
    grey_bin = np.where(v < 70, N_HUES, np.where(v < 180, N_HUES + 1, N_HUES + 2))
    return np.where(achromatic, grey_bin, bins).astype(np.int32)


def ccv_maps(level_rgb: np.ndarray, *, window_px: int) -> np.ndarray:
    """(H, W, 2 * N_COLOURS) float32: per colour, coherent and incoherent fraction of the window."""
    import cv2

    bins = colour_bins(level_rgb)
    h, w = bins.shape
    tau = window_px * window_px
    onehot = np.zeros((h, w, 2 * N_COLOURS), np.float32)
    for b in range(N_COLOURS):
        mask = (bins == b).astype(np.uint8)
        if not mask.any():
            continue
        _, lab, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        coherent = (stats[lab, cv2.CC_STAT_AREA] >= tau) & (mask > 0)
        onehot[..., 2 * b] = coherent
        onehot[..., 2 * b + 1] = (mask > 0) & ~coherent
    return cv2.blur(onehot, (window_px, window_px), borderType=cv2.BORDER_REFLECT)


def hog_maps(level_rgb: np.ndarray, *, window_px: int) -> np.ndarray:
    """(H, W, N_ORIENT + 1) float32: the window's L2-normalised orientation histogram and log mean magnitude."""
    import cv2

    gray = cv2.cvtColor(level_rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag, ang = cv2.cartToPolar(gx, gy, angleInDegrees=True)
    pos = (ang % 180.0) / (180.0 / N_ORIENT)  # continuous bin position in [0, N_ORIENT)
    lo = np.floor(pos).astype(np.int32) % N_ORIENT
    frac = pos - np.floor(pos)
    hi = (lo + 1) % N_ORIENT
    h, w = gray.shape
    votes = np.zeros((h, w, N_ORIENT), np.float32)
    rows, cols = np.indices((h, w))
    votes[rows, cols, lo] += mag * (1.0 - frac)
    votes[rows, cols, hi] += mag * frac
    hist = cv2.blur(votes, (window_px, window_px), borderType=cv2.BORDER_REFLECT)
    # the constant keeps flat regions (no gradient to speak of) near zero instead of amplifying their noise
    norm = np.sqrt((hist * hist).sum(axis=2, keepdims=True)) + 0.05
    mean_mag = cv2.blur(mag, (window_px, window_px), borderType=cv2.BORDER_REFLECT)
    return np.concatenate([hist / norm, np.log1p(20.0 * mean_mag)[..., None]], axis=2)


def level_features(level_rgb: np.ndarray, *, window_px: int) -> np.ndarray:
    """(H, W, FEATURE_DIM) float32 feature of every pixel of one pyramid level."""
    return np.concatenate([ccv_maps(level_rgb, window_px=window_px), hog_maps(level_rgb, window_px=window_px)],
                          axis=2)


def pyramid_features(image_rgb: np.ndarray, *, window_px: int,
                     scales: tuple[int, ...] = LEVEL_SCALES) -> list[np.ndarray]:
    """Features of each pyramid level, finest first."""
    return [level_features(level, window_px=window_px) for level in pyramid(image_rgb, scales)]
