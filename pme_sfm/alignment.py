"""Fitting a similarity between two 3D frames to corresponding points (Umeyama fit, RANSAC fit).

``Similarity`` itself (``dst = scale * R @ src + t``) and the camera centres are in
``pme_sfm.geometry``; No file I/O here.
"""
from __future__ import annotations

import logging

import numpy as np

from pme_sfm.geometry import Similarity

logger = logging.getLogger(__name__)

# Below this ratio of the second to the first principal spread, points are treated as collinear:
# the rotation about their common line is then not determined by the data.
MIN_LINE_SPREAD = 1e-6


def _check_pairs(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"{src.shape=} and {dst.shape=} but expected both (N, 3) with the same N.")
    if len(src) < 3:
        raise ValueError(f"{src.shape=}: a similarity needs at least 3 corresponding points.")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("src and dst must be finite (drop rows with NaN first).")
    return src, dst


def line_spread(points: np.ndarray) -> float:
    """Ratio of the second to the first principal spread of points [N x 3] (0 = collinear, 1 = isotropic
    in a plane). A similarity fitted on points with a small ratio has an ill-determined rotation."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{points.shape=} but expected (N, 3).")
    if len(points) < 2:
        return 0.0
    sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return float(sv[1] / sv[0]) if sv[0] > 0 else 0.0


def fit_similarity(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Similarity:
    """Least-squares similarity with ``dst ≈ scale * R @ src + t`` (Umeyama 1991).

    src, dst: [N x 3] corresponding points, N >= 3, not collinear. ``with_scale=False`` fits a
    rigid transform (scale 1). Raises ValueError on bad shapes, non-finite values, fewer than 3
    points or (numerically) collinear / coincident points in either set.
    """
    src, dst = _check_pairs(src, dst)
    for name, pts in (("src", src), ("dst", dst)):
        spread = line_spread(pts)
        if spread < MIN_LINE_SPREAD:
            raise ValueError(f"{name} points {pts.shape} are collinear or coincident (second/first "
                             f"principal spread {spread:.2e}): the rotation is not determined.")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    src_c, dst_c = src - mu_src, dst - mu_dst
    cov = dst_c.T @ src_c / len(src)
    U, D, Vt = np.linalg.svd(cov)
    # Force a proper rotation (det +1): flip the weakest axis if the best orthogonal map is a reflection.
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = U @ np.diag(S) @ Vt
    if with_scale:
        var_src = (src_c ** 2).sum() / len(src)
        scale = float((D * S).sum() / var_src)
    else:
        scale = 1.0
    t = mu_dst - scale * R @ mu_src
    return Similarity(scale, R, t)


def fit_similarity_ransac(src: np.ndarray, dst: np.ndarray, max_error: float,
                          num_iterations: int = 1000, with_scale: bool = True,
                          random_state: int | np.random.Generator | None = 0,
                          ) -> tuple[Similarity, np.ndarray]:
    """Robust similarity ``dst ≈ scale * R @ src + t`` by RANSAC over minimal 3-point samples.

    src, dst: [N x 3]; max_error: inlier threshold on ``|apply(src) - dst|`` in dst units;
    the best sample's inliers are refitted by least squares (twice, re-selecting inliers).
    Returns (Similarity, inlier_mask [N] bool). Raises ValueError when no sample gives a
    non-degenerate fit with at least 3 inliers.
    """
    src, dst = _check_pairs(src, dst)
    if not max_error > 0:
        raise ValueError(f"max_error must be > 0 (dst units), got {max_error!r}.")
    if num_iterations < 1:
        raise ValueError(f"num_iterations must be >= 1, got {num_iterations!r}.")
    rng = np.random.default_rng(random_state)
    n = len(src)

    def inliers_of(sim: Similarity) -> tuple[np.ndarray, float]:
        err = np.linalg.norm(sim.apply(src) - dst, axis=1)
        mask = err <= max_error
        return mask, float(np.minimum(err, max_error).sum())  # MSAC-style tie-break

    best_mask, best_cost = None, np.inf
    for _ in range(num_iterations):
        sample = rng.choice(n, size=3, replace=False)
        try:
            sim = fit_similarity(src[sample], dst[sample], with_scale=with_scale)
        except ValueError:
            continue
        mask, cost = inliers_of(sim)
        if best_mask is None or (mask.sum(), -cost) > (best_mask.sum(), -best_cost):
            best_mask, best_cost = mask, cost
        if best_mask.all():
            break
    if best_mask is None or best_mask.sum() < 3:
        raise ValueError(f"RANSAC found no similarity with >= 3 inliers within max_error={max_error} "
                         f"among {n} points.")
    sim = fit_similarity(src[best_mask], dst[best_mask], with_scale=with_scale)
    for _ in range(2):
        mask, _ = inliers_of(sim)
        if mask.sum() < 3 or np.array_equal(mask, best_mask):
            break
        try:
            sim = fit_similarity(src[mask], dst[mask], with_scale=with_scale)
        except ValueError:
            break
        best_mask = mask
    mask, _ = inliers_of(sim)
    logger.debug("similarity RANSAC: %d/%d inliers", int(mask.sum()), n)
    return sim, mask
