"""Every frame's joints triangulated from posed cameras (no I/O): the robust DLT of
``geometry.triangulate_dlt`` over all keys (frame, person id, joint) at once, in chunks that bound
its memory, and again for only the keys whose observations changed.

The cameras are fixed here: a long recording's frames cost one batched DLT each, however many
there are (the mapper saw only ``max_mapping_frames`` of them, docs/scale.md).
"""
from __future__ import annotations

import numpy as np

from pme_sfm.geometry import triangulate_dlt
from pme_sfm.reconstruction.correspondences import Observations
from pme_sfm.scene import Camera


def gather_views(obs: Observations, cameras: dict[str, Camera], names: list[str], with_scores: bool = False):
    """All keys seen by at least one of ``names``: (packed keys [N], uv normalised [N x C x 2], valid [N x C])
    and, with ``with_scores``, the detector scores [N x C] (0 where not seen)."""
    packed = {c: obs.packed(c) for c in names}
    allk = np.unique(np.concatenate([packed[c] for c in names])) if names else np.zeros(0, np.int64)
    uv = np.zeros((len(allk), len(names), 2))
    valid = np.zeros((len(allk), len(names)), bool)
    score = np.zeros((len(allk), len(names)))
    for ci, c in enumerate(names):
        idx = np.searchsorted(allk, packed[c])
        uv[idx, ci] = cameras[c].undistort_to_normalized(obs.xy[c])
        valid[idx, ci] = True
        score[idx, ci] = obs.score[c]
    return (allk, uv, valid, score) if with_scores else (allk, uv, valid)


def triangulate_keys(obs: Observations, cameras: dict[str, Camera],
                     cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                     min_angle_deg: float):
    """DLT-triangulate every key seen by >= 2 posed cameras.

    Returns (packed keys [N], points [N x 3] NaN when rejected, views [N x C] bool, camera names).
    """
    names = [c for c in obs.cameras if c in cam_from_world]
    allk, uv, valid, score = gather_views(obs, cameras, names, with_scores=True)
    if len(names) < 2 or len(allk) == 0:
        return allk, np.full((len(allk), 3), np.nan), valid, names
    P = np.stack([np.c_[cam_from_world[c][0], cam_from_world[c][1]] for c in names])
    focal = np.array([0.5 * (cameras[c].K[0, 0] + cameras[c].K[1, 1]) for c in names])
    X = np.full((len(allk), 3), np.nan)
    used = np.zeros_like(valid)
    chunk = 20000  # bounds the memory of the batched SVD
    for s in range(0, len(allk), chunk):
        X[s:s + chunk], used[s:s + chunk], _ = triangulate_dlt(P, uv[s:s + chunk], valid[s:s + chunk],
                                                               focal, max_error_px, min_angle_deg,
                                                               weights=score[s:s + chunk])
    return allk, X, used, names


def _rows_of_keys(obs: Observations, packed_keys: np.ndarray) -> Observations:
    """Only the rows whose key is in ``packed_keys`` (same row order)."""
    out = Observations(duplicate_ids=dict(obs.duplicate_ids))
    for cam in obs.cameras:
        keep = np.isin(obs.packed(cam), packed_keys)
        out.keys[cam], out.xy[cam], out.score[cam] = obs.keys[cam][keep], obs.xy[cam][keep], obs.score[cam][keep]
    return out


def changed_keys(old: Observations, new: Observations) -> np.ndarray:
    """Sorted packed keys whose observations differ between ``old`` and ``new`` in some camera
    (a key gained or lost, or seen at another place or score)."""
    out = [np.zeros(0, np.int64)]
    for cam in new.cameras:
        po, pn = old.packed(cam), new.packed(cam)
        common, io, inn = np.intersect1d(po, pn, assume_unique=True, return_indices=True)
        same = (old.xy[cam][io] == new.xy[cam][inn]).all(1) & (old.score[cam][io] == new.score[cam][inn])
        out += [np.setxor1d(po, pn, assume_unique=True), common[~same]]
    return np.unique(np.concatenate(out))


def retriangulate_changed(old: Observations, new: Observations, allk: np.ndarray, X: np.ndarray,
                          cameras, cam_from_world, max_error_px: float, min_angle_deg: float):
    """``triangulate_keys(new, ...)`` -> (packed keys, points) from the result (allk, X) on ``old``:
    only the keys whose observations changed are triangulated again (each key's point depends on
    its own observations alone), the others keep theirs."""
    changed = changed_keys(old, new)
    k2, X2, _, _ = triangulate_keys(_rows_of_keys(new, changed), cameras, cam_from_world, max_error_px, min_angle_deg)
    names = [c for c in new.cameras if c in cam_from_world]
    new_k = np.unique(np.concatenate([new.packed(c) for c in names])) if names else np.zeros(0, np.int64)
    new_X = np.full((len(new_k), 3), np.nan)
    redo = np.isin(new_k, changed)
    new_X[~redo] = X[np.searchsorted(allk, new_k[~redo])]
    new_X[redo] = X2[np.searchsorted(k2, new_k[redo])]
    return new_k, new_X
