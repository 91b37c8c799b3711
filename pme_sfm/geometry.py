"""Geometry of cameras and points (no I/O): similarities, two-view geometry, triangulation.

Conventions (as COLMAP): camera poses are ``cam_from_world`` ``(R, t)`` with ``x_cam = R @ X + t``;
a two-view geometry is ``cam_b_from_cam_a`` with ``x_b^T E x_a = 0`` on normalised coordinates;
a ``Similarity`` maps a *source* frame into a *destination* frame, ``dst = scale * R @ src + t``
(new_from_old, the convention of ``pycolmap.Sim3d`` and ``Reconstruction.transform``).
Used by matching, reconstruction, merging and the tools; the fits of a similarity to point
pairs (Umeyama, RANSAC) are in ``pme_sfm.alignment``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from pme_sfm.scene import Camera


# ----------------------------------------------------------------------------- similarity and cameras

@dataclass
class Similarity:
    """``dst = scale * R @ src + t``: scale (float, > 0), R [3 x 3] rotation, t [3] (dst units)."""

    scale: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.scale = float(self.scale)
        self.R = np.asarray(self.R, dtype=float).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=float).reshape(3)

    @classmethod
    def identity(cls) -> "Similarity":
        return cls()

    @property
    def matrix(self) -> np.ndarray:
        """The transform as a [3 x 4] matrix ``[scale * R | t]``."""
        return np.hstack([self.scale * self.R, self.t[:, None]])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points [... x 3] from the source into the destination frame; NaN stays NaN."""
        points = np.asarray(points, dtype=float)
        if points.shape[-1:] != (3,):
            raise ValueError(f"{points.shape=} but expected (..., 3).")
        return self.scale * points @ self.R.T + self.t

    def inverse(self) -> "Similarity":
        """The transform from the destination back into the source frame."""
        R_inv = self.R.T
        return Similarity(1.0 / self.scale, R_inv, -(R_inv @ self.t) / self.scale)

    def compose(self, other: "Similarity") -> "Similarity":
        """``self ∘ other``: first ``other``, then ``self``."""
        return Similarity(self.scale * other.scale, self.R @ other.R,
                          self.scale * self.R @ other.t + self.t)

    def apply_to_camera(self, R_cw: np.ndarray, t_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map a world->camera pose (R_cw [3 x 3], t_cw [3]) of the source world into the destination world.

        The camera frame is rescaled with the world so the result is again a rigid world->camera
        pose in destination units: the centre moves to ``apply(centre)``, the viewing directions
        rotate by ``R``. Returns (R' [3 x 3], t' [3]).
        """
        R_cw = np.asarray(R_cw, dtype=float).reshape(3, 3)
        t_cw = np.asarray(t_cw, dtype=float).reshape(3)
        R_new = R_cw @ self.R.T
        t_new = self.scale * t_cw - R_new @ self.t
        return R_new, t_new

    def to_pycolmap(self):
        """This transform as a ``pycolmap.Sim3d`` (e.g. for ``Reconstruction.transform``)."""
        import pycolmap

        return pycolmap.Sim3d(self.scale, pycolmap.Rotation3d(self.R), self.t)


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates [3] of the world->camera pose (R [3 x 3], t [3]): -R^T t."""
    return -np.asarray(R, dtype=float).reshape(3, 3).T @ np.asarray(t, dtype=float).reshape(3)


def image_cam_from_world(image) -> tuple[np.ndarray, np.ndarray]:
    """(R [3 x 3], t [3]) world->camera of a posed pycolmap Image (x_cam = R X + t)."""
    m = np.asarray(image.cam_from_world().matrix(), float)
    return m[:, :3].copy(), m[:, 3].copy()


def frustum_vertices(camera, R: np.ndarray, t: np.ndarray, depth_m: float) -> np.ndarray:
    """World points [5 x 3]: the camera centre, then the image corners (top-left, top-right, bottom-right,
    bottom-left pixel edges) at ``depth_m`` along their (undistorted) rays. ``camera``: a scene Camera."""
    R = np.asarray(R, float).reshape(3, 3)
    t = np.asarray(t, float).reshape(3)
    corners = np.array([[0, 0], [camera.width, 0], [camera.width, camera.height], [0, camera.height]], float) - 0.5
    rays = np.c_[camera.undistort_to_normalized(corners), np.ones(4)]
    return np.vstack([-R.T @ t, (rays * depth_m - t) @ R])  # X = R^T (x_cam - t)


def camera_centers(cam_from_world: dict) -> dict:
    """Camera centres in world coordinates, ``-R^T t``: {name: (R [3 x 3], t [3])} -> {name: [3]}."""
    return {name: camera_center(R, t) for name, (R, t) in cam_from_world.items()}


# ----------------------------------------------------------------------------- two-view geometry

@dataclass
class PairGeometry:
    """A calibrated two-view geometry, cam_b_from_cam_a (the one class for it in the package).

    E: [3 x 3] essential matrix, x_b^T E x_a = 0 on normalised coordinates; R [3 x 3], t [3]
    (|t| = 1, the scale is unknown): x_b = R x_a + t; inliers: [M] bool over the matches it was
    estimated from (None when not kept). ``matching.tracklet_ransac.TrackletPairGeometry`` adds the
    counts of the tracklet-pair RANSAC.
    """

    E: np.ndarray
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray | None = None


def skew(t: np.ndarray) -> np.ndarray:
    """[3 x 3] cross-product matrix of t [3]: skew(t) @ x = t x x."""
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


ESSENTIAL_METHODS = ("ransac", "usac")


def find_essential(xa: np.ndarray, xb: np.ndarray, max_error: float, confidence: float = 0.999,
                   max_iters: int = 1000, min_points: int = 5, method: str = "ransac"):
    """Essential matrix by RANSAC (OpenCV) on normalised correspondences xa, xb [M x 2].

    max_error: inlier threshold in normalised units (pixels / focal). method: "ransac" (OpenCV's
    RANSAC) or "usac" (OpenCV's USAC_DEFAULT: adaptive stopping and local optimisation; deterministic,
    0.7 ms instead of 20 ms for 48 points and 100 iterations here). Returns (E [3 x 3], inliers
    [M] bool), or (None, None) with fewer than ``min_points`` points or no model. Several solutions
    may be stacked by OpenCV; the first is the RANSAC winner.
    """
    import cv2

    if method not in ESSENTIAL_METHODS:
        raise ValueError(f"{method=} but expected one of {ESSENTIAL_METHODS}.")
    if len(xa) < min_points:
        return None, None
    flag = cv2.RANSAC if method == "ransac" else cv2.USAC_DEFAULT
    E, mask = cv2.findEssentialMat(np.ascontiguousarray(xa, np.float64), np.ascontiguousarray(xb, np.float64),
                                   np.eye(3), method=flag, prob=confidence, threshold=max_error, maxIters=max_iters)
    if E is None or mask is None or E.shape[0] < 3:
        return None, None
    return E[:3], mask.ravel().astype(bool)


def mean_focal_px(*cameras) -> float:
    """Mean of fx and fy over the cameras (turns normalised errors into pixels)."""
    return np.mean([f for cam in cameras for f in (cam.K[0, 0], cam.K[1, 1])])


def estimate_essential(cam_a: Camera, cam_b: Camera, xy_a: np.ndarray, xy_b: np.ndarray, max_error_px: float,
                       confidence: float = 0.9999, seed: int = 0, method: str = "ransac") -> PairGeometry | None:
    """Two-view geometry by RANSAC on undistorted normalised points (OpenCV, 4x faster than pycolmap's).

    cam_a, cam_b: ``scene.Camera``; xy_a, xy_b: [M x 2] matched OpenCV pixels. The pixel threshold
    is turned into a normalised one with the mean focal length of both cameras. The inliers are
    those of RANSAC in front of both cameras (``method``: see ``find_essential``). Returns None when
    RANSAC finds no model.
    """
    import cv2

    if len(xy_a) < 5:
        return None
    na, nb = cam_a.undistort_to_normalized(xy_a), cam_b.undistort_to_normalized(xy_b)
    focal = mean_focal_px(cam_a, cam_b)
    cv2.setRNGSeed(int(seed))  # RANSAC sampling is the only randomness
    E, inl = find_essential(na, nb, max_error_px / focal, confidence, max_iters=10000, method=method)
    if E is None:
        return None
    mask = inl.astype(np.uint8)[:, None]
    _, R, t, pose_mask = cv2.recoverPose(E, na, nb, np.eye(3), mask=mask)
    # recoverPose drops points behind either camera: keep only those as inliers
    inl &= pose_mask.ravel() > 0
    return PairGeometry(E=E, R=R, t=t.ravel() / max(np.linalg.norm(t), 1e-12), inliers=inl)


def symmetric_epipolar_px(E: np.ndarray, xa: np.ndarray, xb: np.ndarray, fa: float,
                           fb: float) -> np.ndarray:
    """Symmetric epipolar distance (px) of normalised correspondences xa, xb [... x 2] (broadcast).

    E: [3 x 3], or a stack [K x 3 x 3] with one E per leading index of the points ([K x ... x 2]);
    fa, fb: numbers, or arrays that broadcast with the result."""
    E = np.asarray(E, float)
    a0, a1, b0, b1 = xa[..., 0], xa[..., 1], xb[..., 0], xb[..., 1]
    tail = (1,) * (max(np.ndim(a0), np.ndim(b0)) - 1)

    def e(i, j):
        return E[i, j] if E.ndim == 2 else E[:, i, j].reshape((-1,) + tail)

    # E x_a: the line in b; E^T x_b: the line in a (written out: no homogeneous copies of the points)
    lb0, lb1 = e(0, 0) * a0 + e(0, 1) * a1 + e(0, 2), e(1, 0) * a0 + e(1, 1) * a1 + e(1, 2)
    lb2 = e(2, 0) * a0 + e(2, 1) * a1 + e(2, 2)
    la0, la1 = e(0, 0) * b0 + e(1, 0) * b1 + e(2, 0), e(0, 1) * b0 + e(1, 1) * b1 + e(2, 1)
    num = np.abs(b0 * lb0 + b1 * lb1 + lb2)
    d_b = num / np.maximum(np.sqrt(lb0 * lb0 + lb1 * lb1), 1e-12) * fb
    d_a = num / np.maximum(np.sqrt(la0 * la0 + la1 * la1), 1e-12) * fa
    return (d_a + d_b) / 2


def sampson_error_px(geo: PairGeometry, cam_a: Camera, cam_b: Camera, xy_a: np.ndarray,
                     xy_b: np.ndarray) -> np.ndarray:
    """Sampson distance [M] of matched OpenCV pixels to ``geo.E``, in pixels (mean focal length)."""
    na = np.c_[cam_a.undistort_to_normalized(xy_a), np.ones(len(xy_a))]
    nb = np.c_[cam_b.undistort_to_normalized(xy_b), np.ones(len(xy_b))]
    Ea, Etb = na @ geo.E.T, nb @ geo.E
    num = np.einsum("ij,ij->i", nb, Ea) ** 2
    den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    focal = mean_focal_px(cam_a, cam_b)
    return np.sqrt(num / np.maximum(den, 1e-300)) * focal


# ----------------------------------------------------------------------------- triangulation

def _adjugate_4x4(m: list) -> list:
    """The adjugate of 4 x 4 matrices given as m[i][j] = [N] arrays (Laplace expansion over 2 x 2 minors)."""
    s = [m[0][a] * m[1][b] - m[1][a] * m[0][b] for a, b in _PAIRS_4]
    c = [m[2][a] * m[3][b] - m[3][a] * m[2][b] for a, b in _PAIRS_4]
    # s[k], c[k]: minors of rows (0, 1) and (2, 3) on the column pair _PAIRS_4[k]
    s0, s1, s2, s3, s4, s5 = s
    c0, c1, c2, c3, c4, c5 = c
    return [[m[1][1] * c5 - m[1][2] * c4 + m[1][3] * c3, -m[0][1] * c5 + m[0][2] * c4 - m[0][3] * c3,
             m[3][1] * s5 - m[3][2] * s4 + m[3][3] * s3, -m[2][1] * s5 + m[2][2] * s4 - m[2][3] * s3],
            [-m[1][0] * c5 + m[1][2] * c2 - m[1][3] * c1, m[0][0] * c5 - m[0][2] * c2 + m[0][3] * c1,
             -m[3][0] * s5 + m[3][2] * s2 - m[3][3] * s1, m[2][0] * s5 - m[2][2] * s2 + m[2][3] * s1],
            [m[1][0] * c4 - m[1][1] * c2 + m[1][3] * c0, -m[0][0] * c4 + m[0][1] * c2 - m[0][3] * c0,
             m[3][0] * s4 - m[3][1] * s2 + m[3][3] * s0, -m[2][0] * s4 + m[2][1] * s2 - m[2][3] * s0],
            [-m[1][0] * c3 + m[1][1] * c1 - m[1][2] * c0, m[0][0] * c3 - m[0][1] * c1 + m[0][2] * c0,
             -m[3][0] * s3 + m[3][1] * s1 - m[3][2] * s0, m[2][0] * s3 - m[2][1] * s1 + m[2][2] * s0]]


_PAIRS_4 = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def smallest_right_singular_vectors(A: np.ndarray, tol: float = 1e-15, max_iterations: int = 50) -> np.ndarray:
    """Unit vectors x [N x 4] minimising |A x| for A [N x R x 4]: the last row of SVD's V^T (up to sign).

    Inverse iteration with the adjugate of A^T A (so no per-matrix LAPACK call: numpy's batched SVD
    costs about 10 us per small matrix, most of a long recording's triangulation), from the adjugate's
    column with the largest diagonal, until no entry moves by more than ``tol``; rows that do not
    converge (nearly equal smallest singular values) or are not finite get the SVD. Within 2e-13
    (relative, points) of the SVD on the 3000-frame synthetic scene.
    """
    A = np.asarray(A, float)
    g = [[None] * 4 for _ in range(4)]
    for i in range(4):
        for j in range(i, 4):
            g[i][j] = g[j][i] = np.einsum("nr,nr->n", A[:, :, i], A[:, :, j])
    adj = np.stack([np.stack(row) for row in _adjugate_4x4(g)])                # [4 x 4 x N]
    start = np.abs(np.stack([adj[i, i] for i in range(4)])).argmax(0)
    x = np.take_along_axis(adj, start[None, None], axis=1)[:, 0]                 # [4 x N]
    todo = np.arange(len(A))
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero adjugate (rank < 3): the SVD below
        for it in range(max_iterations):
            if not len(todo):
                break
            # the first iterations on every row (no gather: most rows converge in 2-4), then on the rest
            sub = adj if it < 4 else adj[:, :, todo]
            cur = x if it < 4 else x[:, todo]
            cur = cur / np.sqrt((cur * cur).sum(0))
            nxt = (sub * cur[None]).sum(1)
            nxt /= np.sqrt((nxt * nxt).sum(0))
            nxt *= np.where((nxt * cur).sum(0) < 0, -1.0, 1.0)
            moved = np.abs(nxt - cur).max(0) > tol
            if it < 4:
                x, todo = nxt, np.flatnonzero(moved)
            else:
                x[:, todo], todo = nxt, todo[moved]
    x = x.T
    redo = ~np.isfinite(x).all(1)
    redo[todo] = True
    if redo.any():
        x[redo] = np.linalg.svd(A[redo])[2][:, -1]
    return x


def linear_triangulation(P: np.ndarray, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Linear triangulation of N points: P [C x 3 x 4], uv [N x C x 2], w [N x C] row weights (0 = unused)."""
    rows_u = (uv[..., 0:1] * P[None, :, 2] - P[None, :, 0]) * w[..., None]
    rows_v = (uv[..., 1:2] * P[None, :, 2] - P[None, :, 1]) * w[..., None]
    Xh = smallest_right_singular_vectors(np.concatenate([rows_u, rows_v], axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xh[:, :3] / Xh[:, 3:4]


def reprojection_px(P: np.ndarray, X: np.ndarray, uv: np.ndarray, focal_px: np.ndarray) -> np.ndarray:
    """[N x C] reprojection errors in pixels; points behind a camera (or not finite) get 1e9."""
    Xc = np.einsum("cij,nj->nci", P[:, :, :3], X) + P[None, :, :, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(Xc[..., :2] / Xc[..., 2:3] - uv, axis=-1) * focal_px[None]
    return np.where((Xc[..., 2] > 0) & np.isfinite(e), e, 1e9)


def _pair_hypothesis_blocks(valid: np.ndarray, max_rows: int = 200_000):
    """(point indices, first view, second view) [M] of every point seen by both views of a pair,
    pairs in order (0, 1), (0, 2), ..., in blocks of at most about ``max_rows`` rows (bounded memory)."""
    block, size = [], 0
    c = valid.shape[1]
    for a in range(c):
        for b in range(a + 1, c):
            idx = np.flatnonzero(valid[:, a] & valid[:, b])
            if len(idx):
                block.append((idx, a, b))
                size += len(idx)
            if size >= max_rows:
                yield _block_arrays(block)
                block, size = [], 0
    if block:
        yield _block_arrays(block)


def _block_arrays(block):
    keys = np.concatenate([idx for idx, _, _ in block])
    first = np.concatenate([np.full(len(idx), a) for idx, a, _ in block])
    second = np.concatenate([np.full(len(idx), b) for idx, _, b in block])
    return keys, first, second


def triangulate_dlt(cam_from_world: np.ndarray, uv: np.ndarray, valid: np.ndarray, focal_px: np.ndarray,
                    max_error_px: float, min_angle_deg: float = 1.0, weights: np.ndarray | None = None,
                    num_refinements: int = 3):
    """Robust multi-view triangulation of many points at once (exhaustive two-view RANSAC + DLT).

    cam_from_world: [C x 3 x 4]; uv: [N x C x 2] normalised image coordinates; valid: [N x C] bool;
    focal_px: [C] to express errors in pixels; weights: [N x C] confidence of each observation
    (detector scores; None = all 1). Every pair of views proposes a point; its support is the summed
    weight of the views that reproject within ``max_error_px`` (the pair itself must). The best
    supported hypothesis is refined by DLT on its inliers (re-selecting them ``num_refinements``
    times). Why not "drop the worst view": one gross outlier among three views drags the first DLT
    so far that the worst-looking view is often a good one; with the score as support, a confident
    pair beats a pair that includes a low-score outlier when both explain only themselves.
    Returns (points [N x 3] with NaN where rejected, views used [N x C] bool, errors [N] mean px).
    """
    P = np.asarray(cam_from_world, float)
    valid = np.asarray(valid, bool)
    n, c = valid.shape
    focal_px = np.asarray(focal_px, float)
    w = np.ones((n, c)) if weights is None else np.nan_to_num(np.asarray(weights, float))
    w = np.where(valid, np.maximum(w, 1e-3), 0.0)
    best = np.full(n, -np.inf)
    inl = np.zeros((n, c), bool)
    for keys, first, second in _pair_hypothesis_blocks(valid):
        # every (point, view pair) of the block triangulated at once, as linear_triangulation would
        Pa, Pb = P[first], P[second]
        ua, ub = uv[keys, first], uv[keys, second]
        A = np.stack([ua[:, 0:1] * Pa[:, 2] - Pa[:, 0], ub[:, 0:1] * Pb[:, 2] - Pb[:, 0],
                      ua[:, 1:2] * Pa[:, 2] - Pa[:, 1], ub[:, 1:2] * Pb[:, 2] - Pb[:, 1]], axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            Xh = smallest_right_singular_vectors(A)
            Xp = Xh[:, :3] / Xh[:, 3:4]
        ok = valid[keys] & (reprojection_px(P, Xp, uv[keys], focal_px) <= max_error_px)
        rows = np.arange(len(keys))
        ok &= ok[rows, first][:, None] & ok[rows, second][:, None]  # the pair must explain itself
        # tiny tie-break towards more views, then towards the lower pair index (deterministic)
        support = np.where(ok.any(1), (w[keys] * ok).sum(1) + 1e-6 * ok.sum(1), -np.inf)
        # per point, the first pair (in pair order) with the most support: the order a loop over pairs keeps
        order = np.lexsort((rows, -support, keys))
        head = order[np.r_[True, keys[order][1:] != keys[order][:-1]]]
        better = support[head] > best[keys[head]]
        best[keys[head[better]]] = support[head[better]]
        inl[keys[head[better]]] = ok[head[better]]
    X = np.full((n, 3), np.nan)
    err = np.full((n, c), 1e9)
    active = np.flatnonzero(inl.sum(1) >= 2)
    for _ in range(max(1, int(num_refinements))):
        if len(active) == 0:
            break
        X[active] = linear_triangulation(P, uv[active], inl[active].astype(float))
        err[active] = reprojection_px(P, X[active], uv[active], focal_px)
        new = valid[active] & (err[active] <= max_error_px)
        keep = new.sum(1) >= 2  # a refinement that loses its support keeps the previous inliers
        changed = keep & (new != inl[active]).any(1)
        inl[active[keep]] = new[keep]
        active = active[changed]
    used = inl & (err <= max_error_px)
    nv = used.sum(1)
    ok = (nv >= 2) & np.isfinite(X).all(1)
    # triangulation angle: the widest pair of rays must open by min_angle_deg
    centres = np.stack([-Pc[:, :3].T @ Pc[:, 3] for Pc in P])
    rays = np.nan_to_num(X)[:, None, :] - centres[None]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True) + 1e-12
    cos = np.einsum("nad,nbd->nab", rays, rays)
    pair = used[:, :, None] & used[:, None, :]
    ok &= np.where(pair, cos, 1.0).min(axis=(1, 2)) <= np.cos(np.radians(min_angle_deg))
    X[~ok] = np.nan
    used[~ok] = False
    mean_err = np.where(ok, np.where(used, err, 0).sum(1) / np.maximum(nv, 1), np.nan)
    return X, used, mean_err
