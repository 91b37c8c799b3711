"""Left/right repair (no I/O): 2D detectors often swap a joint's left and right labels in one view;
a detection that fits its mirror joint's 3D point (triangulated without trusting any single view)
and not its own is relabelled, with its partner when that is detected too.
"""
from __future__ import annotations

import numpy as np

from pme_sfm import skeleton
from pme_sfm.reconstruction.correspondences import Observations, pack_keys
from pme_sfm.scene import Camera


def mirror_joints() -> np.ndarray:
    """[17] COCO-17 index of each joint's left/right counterpart (itself for the nose)."""
    names = skeleton.COCO17_JOINTS
    swap = {"l_": "r_", "r_": "l_"}
    return np.array([skeleton.JOINT_INDEX.get(swap.get(n[:2], "") + n[2:], i) if n[:2] in swap else i
                     for i, n in enumerate(names)])


def _point_lookup(points):
    """A function packed keys [N] -> points [N x 3] (NaN for keys not in ``points``, a dict {packed
    key: xyz} or a tuple (packed keys [K] ascending, points [K x 3]))."""
    if isinstance(points, tuple):
        keys_sorted, pts = np.asarray(points[0], np.int64), np.asarray(points[1], float).reshape(-1, 3)
    else:
        keys_all = np.fromiter(points, np.int64, len(points))
        order = np.argsort(keys_all)
        keys_sorted = keys_all[order]
        pts = np.stack([points[k] for k in keys_all[order]]) if len(keys_all) else np.zeros((0, 3))

    def lookup(packed):
        idx = np.clip(np.searchsorted(keys_sorted, packed), 0, max(len(keys_sorted) - 1, 0))
        found = (len(keys_sorted) > 0) & (keys_sorted[idx] == packed) if len(keys_sorted) else\
            np.zeros(len(packed), bool)
        X = np.full((len(packed), 3), np.nan)
        X[found] = pts[idx[found]]
        return X

    return lookup


def _reprojection_errors_px(camera: Camera, R: np.ndarray, t: np.ndarray, X: np.ndarray,
                            xy: np.ndarray) -> np.ndarray:
    """[N] pixel distance of world points X [N x 3] projected by the camera to xy [N x 2]; inf for
    missing points and points behind the camera."""
    e = np.full(len(X), np.inf)
    ok = np.isfinite(X).all(1)
    Xc = X[ok] @ np.asarray(R).T + np.asarray(t).reshape(3)
    front = Xc[:, 2] > 0
    px = camera.project(Xc[front]) if front.any() else np.zeros((0, 2))
    e_ok = np.full(ok.sum(), np.inf)
    e_ok[front] = np.linalg.norm(px - xy[ok][front], axis=1)
    e[ok] = e_ok
    return e


def _flipped_rows(keys: np.ndarray, mkeys: np.ndarray, e_same: np.ndarray, e_mirror: np.ndarray,
                  max_error_px: float) -> np.ndarray:
    """[N] bool: the detections (keys [N x 3], mirrored mkeys) to relabel as their mirror joint."""
    cand = (mkeys[:, 2] != keys[:, 2]) & (e_same > max_error_px) & (e_mirror <= max_error_px)
    # where the mirror joint is detected in this view too, the pair moves together
    packed = pack_keys(keys)
    pos = np.searchsorted(packed, pack_keys(mkeys))
    pos_c = np.minimum(pos, len(packed) - 1)
    has_mirror = (pos < len(packed)) & (packed[pos_c] == pack_keys(mkeys)) & (mkeys[:, 2] != keys[:, 2])
    partner_ok = np.ones(len(keys), bool)
    partner_ok[has_mirror] = (e_mirror[pos_c[has_mirror]] <= max_error_px) &\
        (e_mirror[has_mirror] + e_mirror[pos_c[has_mirror]] < e_same[has_mirror] + e_same[pos_c[has_mirror]])
    flip = cand & partner_ok
    # a detected partner of a flipped joint flips with it (it may itself have fit, e.g. near the body axis)
    flip[pos_c[flip & has_mirror]] = True
    flip &= ~has_mirror | flip[pos_c]
    return flip


def _sorted_unique_rows(keys: np.ndarray) -> np.ndarray:
    """Row order sorting keys [N x 3], without the rows whose key occurs twice (keep neither)."""
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    pk = pack_keys(keys[order])
    dup = np.zeros(len(pk), bool)
    dup[1:] |= pk[1:] == pk[:-1]
    dup[:-1] |= pk[1:] == pk[:-1]
    return order[~dup]


def fix_left_right_swaps(obs: Observations, cameras: dict[str, Camera],
                         cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]], points,
                         max_error_px: float) -> tuple[Observations, dict[str, int]]:
    """Relabel joints whose left/right label is swapped in one view (2D detectors do this often).

    points: {packed key: 3D point}, or (packed keys ascending, points [K x 3]), triangulated without
    trusting any single view (the robust DLT).
    A detection labelled j is relabelled as its mirror joint j' when it reprojects beyond
    ``max_error_px`` from the point of j but within it from the point of j' (and, when j' is
    detected too, the exchanged pair fits better than the given one: both move together).
    A relabelled joint that collides with an unflipped one of the same name is dropped with it.
    Returns (new observations, rows relabelled per camera); the rows stay sorted by key.
    """
    mirror = mirror_joints()
    lookup = _point_lookup(points)
    out = Observations(duplicate_ids=dict(obs.duplicate_ids))
    counts = {}
    for cam in obs.cameras:
        keys, xy, score = obs.keys[cam].copy(), obs.xy[cam], obs.score[cam]
        if cam not in cam_from_world or len(keys) == 0:
            out.keys[cam], out.xy[cam], out.score[cam] = keys, xy, score
            continue
        R, t = cam_from_world[cam]
        mkeys = keys.copy()
        mkeys[:, 2] = mirror[keys[:, 2]]
        e_same = _reprojection_errors_px(cameras[cam], R, t, lookup(pack_keys(keys)), xy)
        e_mirror = _reprojection_errors_px(cameras[cam], R, t, lookup(pack_keys(mkeys)), xy)
        flip = _flipped_rows(keys, mkeys, e_same, e_mirror, max_error_px)
        keys[flip, 2] = mirror[keys[flip, 2]]
        order = _sorted_unique_rows(keys)
        out.keys[cam], out.xy[cam], out.score[cam] = keys[order], xy[order], score[order]
        counts[cam] = int(flip.sum())
    return out, counts
