"""Camera pose errors of an estimate against ground truth, after a similarity alignment, and 2D joints
against a known calibration (no I/O)."""
from __future__ import annotations

import logging

import numpy as np

from pme_sfm.alignment import fit_similarity, line_spread
from pme_sfm.geometry import Similarity, camera_centers, linear_triangulation

logger = logging.getLogger(__name__)


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of the relative rotation R_a R_b^T, degrees in [0, 180]. R_a, R_b: [3 x 3]."""
    R_rel = np.asarray(R_a, dtype=float) @ np.asarray(R_b, dtype=float).T
    # atan2 of sine and cosine parts: arccos alone loses precision near 0 deg (~1e-6 deg floor).
    cos = (np.trace(R_rel) - 1.0) / 2.0
    sin = 0.5 * np.linalg.norm([R_rel[2, 1] - R_rel[1, 2], R_rel[0, 2] - R_rel[2, 0], R_rel[1, 0] - R_rel[0, 1]])
    return float(np.degrees(np.arctan2(sin, cos)))


def relative_rotation_change_deg(poses_a: dict, poses_b: dict) -> float:
    """Largest angle between the relative rotations R_j R_i^T of two sets of {camera: (R, t)} poses over
    the cameras of both (gauge-free), degrees; NaN with fewer than two such cameras."""
    names = sorted(set(poses_a) & set(poses_b))
    return max((rotation_error_deg(poses_a[j][0] @ poses_a[i][0].T, poses_b[j][0] @ poses_b[i][0].T)
                for k, i in enumerate(names) for j in names[k + 1:]), default=float("nan"))


def camera_errors(est: dict, gt: dict, align: str = "similarity",
                  points_est: np.ndarray | None = None, points_gt: np.ndarray | None = None) -> dict:
    """Camera pose errors of an estimate against GT, after an optional similarity alignment.

    est, gt: {camera name: (R [3 x 3], t [3])} world->camera (x_cam = R X + t); GT in metres.
    align: "similarity" fits est->GT world (``fit_similarity`` with scale) on the camera centres of
    the cameras in both, or — when ``points_est`` / ``points_gt`` ([N x 3] corresponding world
    points, e.g. triangulated and GT joints; rows with NaN are dropped) are given — on those
    points instead (needed when the centres are (nearly) collinear: the rotation about their line
    is then undetermined). "none" compares the poses as they are.

    Returns dict: per_camera {name: {rotation_deg, position_m}} for cameras in both; rotation_deg_max,
    rotation_deg_median, position_m_max, position_m_median (GT units); position_rel_max/median
    (position error / scene size, scene size = max distance between any two GT camera centres);
    scale (fitted similarity scale; est lengths times scale = GT lengths, 1 = metric scale right;
    1 for align="none"); scale_error_rel = |1/scale - 1| (relative error of est lengths);
    scene_size_m; similarity (the fitted est->GT ``Similarity``, apply it to est 3D points);
    registered (sorted names in both est and gt), missing (GT names absent from est), extra (est
    names absent from gt). Statistics are NaN when no camera is registered. Raises ValueError when
    the similarity cannot be fitted (fewer than 3 cameras/points, collinear centres without points).
    """
    registered = sorted(set(est) & set(gt))
    missing = sorted(set(gt) - set(est))
    extra = sorted(set(est) - set(gt))
    centers_est = camera_centers({n: est[n] for n in registered})
    centers_gt_all = camera_centers(gt)
    gt_c = np.array(list(centers_gt_all.values())).reshape(-1, 3)
    scene_size = float(np.max(np.linalg.norm(gt_c[:, None] - gt_c[None], axis=-1))) if len(gt_c) > 1 else 0.0

    sim = _alignment(align, registered, centers_est, centers_gt_all, points_est, points_gt)
    per_camera = {}
    for name in registered:
        R_al, t_al = sim.apply_to_camera(*est[name])
        R_gt = np.asarray(gt[name][0], dtype=float).reshape(3, 3)
        center_al = -R_al.T @ t_al
        per_camera[name] = {
            "rotation_deg": rotation_error_deg(R_al, R_gt),
            "position_m": float(np.linalg.norm(center_al - centers_gt_all[name])),
        }
    rot = np.array([v["rotation_deg"] for v in per_camera.values()])
    pos = np.array([v["position_m"] for v in per_camera.values()])

    def stat(f, x):
        return float(f(x)) if len(x) else float("nan")

    rel = pos / scene_size if scene_size > 0 else np.full_like(pos, np.nan)
    return dict(
        per_camera=per_camera,
        rotation_deg_max=stat(np.max, rot), rotation_deg_median=stat(np.median, rot),
        position_m_max=stat(np.max, pos), position_m_median=stat(np.median, pos),
        position_rel_max=stat(np.max, rel), position_rel_median=stat(np.median, rel),
        scale=sim.scale, scale_error_rel=abs(1.0 / sim.scale - 1.0),
        scene_size_m=scene_size, similarity=sim,
        registered=registered, missing=missing, extra=extra,
    )


def _alignment(align: str, registered: list[str], centers_est: dict, centers_gt: dict,
               points_est: np.ndarray | None, points_gt: np.ndarray | None) -> Similarity:
    """The est->GT similarity of ``camera_errors``: on the points when given, else on the camera centres."""
    if align == "none":
        return Similarity.identity()
    if align != "similarity":
        raise ValueError(f"align must be 'similarity' or 'none', got {align!r}.")
    if (points_est is None) != (points_gt is None):
        raise ValueError("pass both points_est and points_gt, or neither.")
    if points_est is not None:
        src = np.asarray(points_est, dtype=float)
        dst = np.asarray(points_gt, dtype=float)
        if src.ndim != 2 or src.shape[1:] != (3,) or src.shape != dst.shape:
            raise ValueError(f"{src.shape=} (points_est) and {dst.shape=} (points_gt) but expected "
                             "both (N, 3) with the same N.")
        keep = np.isfinite(src).all(axis=1) & np.isfinite(dst).all(axis=1)
        return fit_similarity(src[keep], dst[keep])
    src = np.array([centers_est[n] for n in registered]).reshape(-1, 3)
    dst = np.array([centers_gt[n] for n in registered]).reshape(-1, 3)
    if len(src) >= 3 and line_spread(dst) < 1e-2:
        logger.warning("camera centres are nearly collinear (spread ratio %.1e): the alignment "
                       "rotation is ill-determined; pass points_est/points_gt", line_spread(dst))
    try:
        return fit_similarity(src, dst)
    except ValueError as e:
        raise ValueError(f"cannot align on the camera centres of {registered}: {e} "
                         "Pass corresponding points (points_est, points_gt) instead.") from None


def leave_one_out_reprojection_px(views: dict, cameras: dict, cam_from_world: dict, min_score: float = 0.3,
                                  joints=None) -> np.ndarray:
    """2D joints of known people checked against a calibration, one number per joint view.

    views: {camera: {person: [17 x 3] (x, y, score)}} with the same person names in every camera; cameras:
    ``scene.Camera`` per camera; cam_from_world: {camera: (R, t)}. Each joint scoring >= ``min_score`` in at
    least 3 views is triangulated (DLT) from its other views and reprojected into this one: the error (px)
    measures that view's 2D joint, not the other views' (each is left out in turn). joints: COCO-17 indices.
    """
    people = sorted({p for per_cam in views.values() for p in per_cam})
    errors = []
    for person in people:
        for j in range(17) if joints is None else joints:
            seen = [c for c in views if person in views[c] and views[c][person][j, 2] >= min_score]
            if len(seen) < 3:
                continue
            P = np.stack([np.hstack([cam_from_world[c][0], np.reshape(cam_from_world[c][1], (3, 1))]) for c in seen])
            xy = np.stack([cameras[c].undistort_to_normalized(views[c][person][j, None, :2])[0] for c in seen])
            for i, cam in enumerate(seen):
                others = [k for k in range(len(seen)) if k != i]
                X = linear_triangulation(P[others], xy[others][None], np.ones((1, len(others))))[0]
                R, t = cam_from_world[cam]
                x_cam = np.asarray(R) @ X + np.ravel(t)
                errors.append(float(np.linalg.norm(cameras[cam].project(x_cam[None])[0] - views[cam][person][j, :2])))
    return np.asarray(errors)
