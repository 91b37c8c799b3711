"""Checks of the stage ``match`` on whole views and camera pairs: at most ``max_people_per_view`` detections
per view, and cameras whose matches fit no two-view geometry left unmatched. Pure: no I/O.
"""
from __future__ import annotations

import numpy as np

from pme_sfm.scene import PoseFrame, Scene


def pair_correspondences(scene: Scene, ids: dict[tuple[str, int], np.ndarray], cam_a: str, cam_b: str,
                         min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """Joints [M x 2] of cam_a and cam_b that the same id holds in the same frame (both scoring
    >= ``min_score``)."""
    xy_a, xy_b = [], []
    for f, pf_a in scene.poses.get(cam_a, {}).items():
        pf_b = scene.poses.get(cam_b, {}).get(f)
        ids_a, ids_b = ids.get((cam_a, f)), ids.get((cam_b, f))
        if pf_b is None or ids_a is None or ids_b is None:
            continue
        for da, pid in enumerate(ids_a):
            hits = np.flatnonzero(ids_b == pid) if pid >= 0 else ()
            if len(hits) != 1:
                continue
            ka, kb = pf_a.keypoints[da], pf_b.keypoints[hits[0]]
            ok = (ka[:, 2] >= min_score) & (kb[:, 2] >= min_score)
            xy_a.append(ka[ok, :2])
            xy_b.append(kb[ok, :2])
    if not xy_a:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(xy_a), np.concatenate(xy_b)


def unmatch_unsupported_cameras(scene: Scene, ids: dict[tuple[str, int], np.ndarray], min_inlier_ratio: float,
                                min_score: float, max_points: int = 2000, noise_px: float = 3.0
                                ) -> tuple[dict[str, float], dict[str, float]]:
    """Leave unmatched (-1, in place) the cameras whose matches fit no two-view geometry.

    Matching makes clusters of 2..N members whatever the cameras see: two cameras that share no
    person still get "matches". The joints of true matches fit an essential matrix (inlier ratios
    0.43-0.99 on pose2sim, Shelf, pizza and the synthetic scenes); those of people who are not the
    same fit one at 0.18-0.79, so this catches only some such cameras (the reconstruction's rigidity
    check catches the rest, docs/reliability.md). A camera none of whose pairs reaches
    ``min_inlier_ratio`` is unmatched; a pair whose two cameras both reached it already is not tested
    (with many cameras most pairs). Returns ({"a-b": inlier ratio of each pair tested}, {unmatched camera:
    its best ratio}).
    """
    from pme_sfm.geometry import estimate_essential

    cams = [c for c in scene.camera_names if c in scene.poses]
    ratios: dict[str, float] = {}
    best = {c: None for c in cams}
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            if min(best[a] or 0.0, best[b] or 0.0) >= min_inlier_ratio:
                continue  # both cameras already fit another camera: this pair decides nothing
            xy_a, xy_b = pair_correspondences(scene, ids, a, b, min_score)
            if len(xy_a) < 15:
                continue
            if len(xy_a) > max_points:  # evenly spread: RANSAC time grows with the points
                keep = np.linspace(0, len(xy_a) - 1, max_points).astype(int)
                xy_a, xy_b = xy_a[keep], xy_b[keep]
            geo = estimate_essential(scene.cameras[a], scene.cameras[b], xy_a, xy_b, 3.0 * noise_px)
            ratio = 0.0 if geo is None else float(geo.inliers.mean())
            ratios[f"{a}-{b}"] = round(ratio, 3)
            for c in (a, b):
                best[c] = ratio if best[c] is None else max(best[c], ratio)
    unsupported = {c: r for c, r in best.items() if r is not None and r < min_inlier_ratio}
    for (cam, f), v in ids.items():
        if cam in unsupported:
            v[:] = -1
    return ratios, unsupported


def cap_people_per_view(scene: Scene, limit: int, min_joint_score: float
                        ) -> tuple[Scene, dict[tuple[str, int], np.ndarray]]:
    """The scene with at most ``limit`` detections per camera and frame (those with the most joints
    scoring >= ``min_joint_score``, then the highest total score), and for each capped view the
    indices of the kept entries in file order. The scene itself is returned when nothing is capped."""
    kept: dict[tuple[str, int], np.ndarray] = {}
    poses = {}
    for cam, frames in scene.poses.items():
        poses[cam] = dict(frames)
        for f, pf in frames.items():
            if len(pf) <= limit:
                continue
            scores = pf.keypoints[..., 2]
            order = np.lexsort((-scores.sum(1), -(scores >= min_joint_score).sum(1)))
            keep = np.sort(order[:limit])
            kept[(cam, f)] = keep
            poses[cam][f] = PoseFrame(pf.keypoints[keep], None if pf.features is None else pf.features[keep])
    if not kept:
        return scene, {}
    return Scene(root=scene.root, cameras=scene.cameras, poses=poses), kept
