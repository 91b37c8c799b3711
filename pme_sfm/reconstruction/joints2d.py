"""What the 2D pose model tells us, used on each tracklet's joints before they become correspondences.

A tracklet here is one matched person in one camera over the frames: the pose entries of camera ``c``
whose id is ``i`` (the single-view tracklets that the matching joined under one id). Two signals are
cleaned along it, each optional (``reconstruct`` options ``fix_2d_flips``, ``smooth_2d_frames``):

- left/right flips: a pose model labels a limb's left and right joints from one image, and a view of a
  person side-on or from behind flips them for a frame or two. A frame whose mirrored limb group
  (arms, legs, eyes and ears) lies much closer to its neighbouring frames than the group as labelled
  is relabelled. (``skeletons.fix_left_right_swaps`` repairs swaps against the 3D points instead;
  this works in one view, before the cameras exist.)
- temporal smoothing: a centred running median of every joint over its tracklet's frames (as
  ``skeletons.median_filter`` does in 3D), which passes steady motion and removes short jumps.

Joints far outside the person's box are a detect-stage signal (MoveNet's ``max_outside_box_frac``), where
the box is known: the pose files keep no boxes. No I/O here.
"""
from __future__ import annotations

import logging
import warnings

import numpy as np

from pme_sfm import skeleton
from pme_sfm.reconstruction.left_right import mirror_joints
from pme_sfm.reconstruction.skeletons import running_median
from pme_sfm.scene import PoseFrame, Scene

logger = logging.getLogger(__name__)

_J = skeleton.JOINT_INDEX
# Limb groups relabelled together: a flip usually takes a whole arm pair or leg pair, not one joint.
FLIP_GROUPS = tuple(tuple(_J[f"l_{n}"] for n in names) for names in
                    (("shoulder", "elbow", "wrist"), ("hip", "knee", "ankle"), ("eye", "ear")))


def _valid_xy(K: np.ndarray, min_score: float) -> np.ndarray:
    """[T x 17 x 3] -> [T x 17 x 2] with NaN where the joint scores below ``min_score``."""
    xy = K[..., :2].astype(float).copy()
    xy[~((K[..., 2] >= min_score) & (K[..., 2] > 0))] = np.nan
    return xy


def fix_tracklet_flips(frames: np.ndarray, K: np.ndarray, min_score: float = 0.3, window_frames: int = 2,
                       max_ratio: float = 0.5, min_gain_px: float = 5.0) -> tuple[np.ndarray, int]:
    """Relabel the left/right joints of frames whose limb group is flipped against its neighbours.

    frames [T] ascending frame numbers, K [T x 17 x 3] one tracklet's joints. For each frame and each
    of ``FLIP_GROUPS``, the reference is the median position of each joint over the other frames within
    +-``window_frames`` frame numbers; the group is swapped when the mirrored labels lie, in the mean,
    within ``max_ratio`` of the distance of the labels as given, and at least ``min_gain_px`` closer (both
    joints of at least two pairs seen; a person side-on, whose left and right overlap, is left alone).
    Decisions use the input labels of the neighbours (a single flipped neighbour is outvoted by the
    median). Returns (the relabelled copy, the number of groups swapped).
    """
    frames, K = np.asarray(frames), np.asarray(K, float)
    if K.ndim != 3 or K.shape[1:] != (skeleton.NUM_JOINTS, 3) or len(frames) != len(K):
        raise ValueError(f"{K.shape=}, {frames.shape=}: expected [T x 17 x 3] and [T]")
    xy, out, mirror, swaps = _valid_xy(K, min_score), K.copy(), mirror_joints(), 0
    for i, f in enumerate(frames):
        near = np.flatnonzero((np.abs(frames - f) <= window_frames) & (np.arange(len(frames)) != i))
        if len(near) < 2:
            continue
        with warnings.catch_warnings():  # all-NaN slices: joints not seen nearby, expected
            warnings.simplefilter("ignore", RuntimeWarning)
            ref = np.nanmedian(xy[near], axis=0)
        for group in FLIP_GROUPS:
            left = np.asarray(group)
            both = left[np.isfinite(xy[i, left]).all(1) & np.isfinite(xy[i, mirror[left]]).all(1)
                        & np.isfinite(ref[left]).all(1) & np.isfinite(ref[mirror[left]]).all(1)]
            if len(both) < 2:
                continue
            js = np.concatenate([both, mirror[both]])
            same = np.linalg.norm(xy[i, js] - ref[js], axis=1).mean()
            mirrored = np.linalg.norm(xy[i, mirror[js]] - ref[js], axis=1).mean()
            if mirrored < max_ratio * same and same - mirrored >= min_gain_px:
                g = np.concatenate([left, mirror[left]])
                out[i, g] = K[i, mirror[g]]
                swaps += 1
    return out, swaps


def smooth_tracklet(frames: np.ndarray, K: np.ndarray, window_frames: int, min_score: float = 0.3
                    ) -> tuple[np.ndarray, int]:
    """Centred running median of each joint's pixels over ``window_frames`` frame numbers (odd).

    Only joints scoring >= ``min_score`` take part and change; scores are kept. As
    ``skeletons.median_filter``: as many samples after as before, so ramps pass unchanged.
    Returns (the smoothed copy, the number of joints moved).
    """
    frames, K = np.asarray(frames), np.asarray(K, float)
    half, out = int(window_frames) // 2, K.copy()
    if half <= 0:
        return out, 0
    ok_all = (K[..., 2] >= min_score) & (K[..., 2] > 0) & np.isfinite(K[..., :2]).all(-1)
    for j in range(K.shape[1]):
        ok = ok_all[:, j]
        if ok.sum() >= 3:
            out[ok, j, :2] = running_median(frames[ok], K[ok, j, :2], half)
    return out, int((np.abs(out[..., :2] - K[..., :2]) > 0).any(-1).sum())


def tracklets(scene: Scene, identities: dict[tuple[str, int], np.ndarray]
              ) -> dict[tuple[str, int], list[tuple[int, int]]]:
    """{(camera, id): [(frame, pose row), ...] in frame order}; ids seen twice in one view are left out."""
    out: dict[tuple[str, int], list[tuple[int, int]]] = {}
    for cam in scene.camera_names:
        for frame, pf in sorted(scene.poses.get(cam, {}).items()):
            ids = identities.get((cam, frame))
            if ids is None or len(ids) != len(pf):
                continue
            ids = np.asarray(ids, int)
            uniq, counts = np.unique(ids[ids >= 0], return_counts=True)
            for row in np.flatnonzero(np.isin(ids, uniq[counts == 1])):
                out.setdefault((cam, int(ids[row])), []).append((frame, int(row)))
    return out


def clean_tracklet_joints(scene: Scene, identities: dict[tuple[str, int], np.ndarray], fix_flips: bool,
                          smooth_frames: int, min_score: float = 0.3) -> tuple[Scene, dict]:
    """The scene with every tracklet's joints relabelled and/or smoothed (a copy; the input is kept).

    Returns (scene, {"left_right_flips_2d": n, "joints_smoothed_2d": n}); the scene itself when both
    signals are off.
    """
    stats = {"left_right_flips_2d": 0, "joints_smoothed_2d": 0}
    if not fix_flips and int(smooth_frames) <= 1:
        return scene, stats
    detections = {cam: {f: PoseFrame(pf.keypoints.copy(), pf.features) for f, pf in per_cam.items()}
             for cam, per_cam in scene.poses.items()}
    found = tracklets(scene, identities)
    for (cam, _), rows in found.items():
        frames = np.array([f for f, _ in rows])
        K = np.stack([scene.poses[cam][f].keypoints[r] for f, r in rows])
        if fix_flips:
            K, n = fix_tracklet_flips(frames, K, min_score)
            stats["left_right_flips_2d"] += n
        if int(smooth_frames) > 1:
            K, n = smooth_tracklet(frames, K, smooth_frames, min_score)
            stats["joints_smoothed_2d"] += n
        for (f, r), k in zip(rows, K):
            detections[cam][f].keypoints[r] = k
    logger.info("2D joints of %d tracklets: %s", len(found), stats)
    return Scene(scene.root, scene.cameras, detections), stats
