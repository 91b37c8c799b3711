"""Perturbations of real 2D detections, for robustness studies (no file I/O).

``square_noise`` is the detection noise of the PME paper's Table 6 (Xu & Kitani, WACV 2024): each
detected joint is moved to a position drawn uniformly from an N x N pixel square centred on it.
"""
from __future__ import annotations

import numpy as np


def square_noise(keypoints: np.ndarray, size_px: float, seed: int | np.random.Generator) -> np.ndarray:
    """Move every detected joint to a uniform random position in a ``size_px`` square around it.

    keypoints: [... x 3] (x, y, score) in pixels; joints with score <= 0 (missing) stay as they are,
    and the scores are kept. The offset of each joint is drawn from U(-size_px / 2, size_px / 2) on x
    and y independently, so ``size_px = 0`` returns the input unchanged. ``seed``: an int or a
    numpy Generator (the same seed gives the same noise). Returns a new array of the same shape.
    """
    keypoints = np.asarray(keypoints, float)
    if keypoints.ndim < 1 or keypoints.shape[-1] != 3:
        raise ValueError(f"{keypoints.shape=} but expected (..., 3) rows of (x, y, score).")
    if not np.isfinite(size_px) or size_px < 0:
        raise ValueError(f"{size_px=} but expected a square side >= 0 pixels.")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    out = keypoints.copy()
    offsets = rng.uniform(-0.5, 0.5, size=keypoints.shape[:-1] + (2,)) * size_px
    seen = keypoints[..., 2] > 0
    out[..., :2] = np.where(seen[..., None], keypoints[..., :2] + offsets, keypoints[..., :2])
    return out
