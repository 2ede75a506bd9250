"""Pixel classes: one Gaussian mixture per class over the (standardised, PCA-reduced) neighbourhood features.

A class's likelihood is the max over its kernels' densities (the thesis), and the classes' likelihoods are
normalised to sum to 1 over the classes (equal class priors): L_c(x) = max_k N_k(x) / sum_c' max_k N_k(x), a
value in [0, 1] comparable between pixels, levels and images. A pixel takes its most likely class and is
background when no class exceeds 0.3 (the thesis's rule: the pixel is close to none of the classes more than
to the others).

Why not an absolute normalisation (e.g. the chi2 probability of lying inside a kernel's ellipsoid): measured
on the orchard tiles it drops ~30 % of the apple pixels by construction (a Gaussian puts 30 % of its own samples
outside its 70 % ellipsoid), and the brightest, most uniform fruit interiors, more extreme than any training
window, fall outside every kernel; the class-normalised value keeps them (see benchmarks/label_bench.py).
`chi2_likelihoods` keeps that absolute measure for diagnostics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harvestcli.core.errors import ModelError


@dataclass(kw_only=True)
class PixelModel:
    """Feature standardisation + PCA, and the kernels of every class (class 0 is apple)."""

    class_names: list[str]
    feat_mean: np.ndarray  # (F,)
    feat_std: np.ndarray  # (F,)
    projection: np.ndarray  # (F, D) PCA axes
    kernel_class: np.ndarray  # (K,) int: which class each kernel belongs to
    kernel_mean: np.ndarray  # (K, D)
    kernel_var: np.ndarray  # (K, D) diagonal covariances
    background_below: float = 0.3

    @property
    def dim(self) -> int:
        return int(self.projection.shape[1])

    def project(self, features: np.ndarray) -> np.ndarray:
        """(..., F) raw features → (N, D) reduced ones."""
        flat = features.reshape(-1, features.shape[-1]).astype(np.float32)
        return ((flat - self.feat_mean) / self.feat_std) @ self.projection

    def _d2(self, features: np.ndarray) -> np.ndarray:
        z = self.project(features)  # (N, D)
        inv = 1.0 / self.kernel_var  # (K, D)
        # d2[n, k] = sum_d (z - m)^2 / v, expanded into matrix products
        d2 = (z * z) @ inv.T - 2.0 * z @ (self.kernel_mean * inv).T + (self.kernel_mean ** 2 * inv).sum(axis=1)
        return np.maximum(d2, 0.0)

    def _per_class(self, per_kernel: np.ndarray) -> np.ndarray:
        out = np.full((per_kernel.shape[0], len(self.class_names)), -np.inf, np.float32)
        for c in range(len(self.class_names)):
            sel = self.kernel_class == c
            if sel.any():
                out[:, c] = per_kernel[:, sel].max(axis=1)
        return out

    def log_densities(self, features: np.ndarray) -> np.ndarray:
        """(N, C) log density of each class: the max over its kernels (constants common to all kernels dropped)."""
        d2 = self._d2(features)
        log_norm = -0.5 * np.log(self.kernel_var).sum(axis=1)  # kernel volume
        return self._per_class((log_norm[None] - 0.5 * d2).astype(np.float32))

    def posteriors(self, features: np.ndarray) -> np.ndarray:
        """(N, C) class likelihoods normalised over the classes (rows sum to 1)."""
        dens = self.log_densities(features)
        dens = dens - dens.max(axis=1, keepdims=True)
        p = np.exp(dens)
        return (p / p.sum(axis=1, keepdims=True)).astype(np.float32)

    def chi2_likelihoods(self, features: np.ndarray) -> np.ndarray:
        """(N, C) absolute likelihoods: P(chi2_D > d2) of each class's nearest kernel (1 at a mean)."""
        from scipy.special import gammaincc

        d2 = self._d2(features)
        return gammaincc(0.5 * self.dim, 0.5 * -self._per_class(-d2)).astype(np.float32)

    def likelihoods(self, features: np.ndarray) -> np.ndarray:
        """(H, W, F) features → (H, W, C) class likelihoods in [0, 1], summing to 1 over the classes."""
        return self.posteriors(features).reshape(*features.shape[:-1], len(self.class_names))

    def classify(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels (H, W) int with -1 = background, apple likelihood (H, W)) for one level's features."""
        shape = features.shape[:-1]
        post = self.posteriors(features)
        best = post.argmax(axis=1)
        labels = np.where(post[np.arange(len(best)), best] > self.background_below, best, -1)
        return labels.reshape(shape), post[:, 0].reshape(shape)

    def apple_map(self, features: np.ndarray) -> np.ndarray:
        """(H, W) float32 foreground map: the apple likelihood where apple is the pixel's class, else 0."""
        labels, apple = self.classify(features)
        return np.where(labels == 0, apple, 0.0).astype(np.float32)


def fit_pca(samples: np.ndarray, *, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Standardisation (mean, std) and the top `dim` principal axes (F, dim) of the pooled samples."""
    mean = samples.mean(axis=0)
    std = samples.std(axis=0) + 1e-3
    z = (samples - mean) / std
    _, _, vt = np.linalg.svd(z - z.mean(axis=0), full_matrices=False)
    dim = min(dim, vt.shape[0])
    return mean.astype(np.float32), std.astype(np.float32), vt[:dim].T.astype(np.float32)


def fit_mixture(z: np.ndarray, *, n_kernels: int, seed: int = 0, iterations: int = 100
                ) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal Gaussian mixture of (N, D) samples → (means (k, D), variances (k, D)).

    A small NumPy EM (OpenCV 5's wheels no longer ship cv2.ml): k-means++ start (cv2.kmeans), then EM with a
    variance floor; k is lowered so every kernel keeps at least ~10 samples.
    """
    import cv2

    n, d = z.shape
    if n < 2:
        raise ModelError(f"cannot fit a Gaussian mixture to {n} sample(s)")
    k = max(1, min(n_kernels, n // 10))
    floor = 1e-2  # variance floor (features are standardised: 1 is the pooled variance)
    if k == 1:
        return z.mean(axis=0, keepdims=True).astype(np.float32), np.maximum(z.var(axis=0, keepdims=True), floor).astype(np.float32)
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    _, assign, _ = cv2.kmeans(z.astype(np.float32), k, None, crit, 3, cv2.KMEANS_PP_CENTERS)
    resp = np.eye(k)[assign.ravel()]  # (N, k) hard start
    x = z.astype(np.float64)
    prev = -np.inf
    for _ in range(iterations):
        nk = resp.sum(axis=0) + 1e-9
        weights = nk / n
        means = (resp.T @ x) / nk[:, None]
        variances = np.maximum((resp.T @ (x * x)) / nk[:, None] - means ** 2, floor)
        # E step in log space
        log_p = (-0.5 * (((x[:, None, :] - means[None]) ** 2) / variances[None]).sum(axis=2)
                 - 0.5 * np.log(variances).sum(axis=1)[None] + np.log(weights)[None])
        top = log_p.max(axis=1, keepdims=True)
        ll = float((top[:, 0] + np.log(np.exp(log_p - top).sum(axis=1))).sum())
        resp = np.exp(log_p - top)
        resp /= resp.sum(axis=1, keepdims=True)
        if ll - prev < 1e-6 * abs(ll):
            break
        prev = ll
    keep = resp.sum(axis=0) >= 2  # drop kernels that lost their samples
    return means[keep].astype(np.float32), variances[keep].astype(np.float32)
