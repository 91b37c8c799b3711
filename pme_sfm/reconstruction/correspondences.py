"""Joint-to-joint correspondences across static cameras from matched person ids.

A keypoint is one detected joint of one matched person in one frame of one camera, named by its
key (frame, person id, joint). Two cameras correspond on every key both have: the same joint of the
same person in the same frame. No I/O here.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from pme_sfm import skeleton
from pme_sfm.scene import Scene

logger = logging.getLogger(__name__)

# Keys are packed into one int64 so that set operations between cameras are fast.
_JOINT_BITS, _PERSON_BITS = 5, 21


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """[N x 3] (frame, person id, joint) -> [N] int64, ordered like the rows sorted lexicographically."""
    keys = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
    return (keys[:, 0] << (_PERSON_BITS + _JOINT_BITS)) | (keys[:, 1] << _JOINT_BITS) | keys[:, 2]


def unpack_keys(packed: np.ndarray) -> np.ndarray:
    packed = np.asarray(packed, dtype=np.int64)
    return np.stack([packed >> (_PERSON_BITS + _JOINT_BITS),
                     (packed >> _JOINT_BITS) & ((1 << _PERSON_BITS) - 1),
                     packed & ((1 << _JOINT_BITS) - 1)], axis=1)


@dataclass
class Observations:
    """The thresholded joints of matched people, per camera, rows sorted by (frame, person id, joint).

    keys:  {camera: [N x 3] int (frame, person id, joint)}  -- row i is COLMAP point2D_idx i
    xy:    {camera: [N x 2] float, OpenCV pixels}
    score: {camera: [N] detector confidence}
    """

    keys: dict[str, np.ndarray] = field(default_factory=dict)
    xy: dict[str, np.ndarray] = field(default_factory=dict)
    score: dict[str, np.ndarray] = field(default_factory=dict)
    duplicate_ids: dict[str, int] = field(default_factory=dict)  # entries dropped: id seen twice

    @property
    def cameras(self) -> list[str]:
        return list(self.keys)

    def packed(self, camera: str) -> np.ndarray:
        return pack_keys(self.keys[camera])

    def subset(self, joints) -> "Observations":
        """Only the rows of the given COCO-17 joints (same row order)."""
        return self._rows(2, np.asarray(list(joints), dtype=int))

    def frames_subset(self, frames) -> "Observations":
        """Only the rows of the given frames (same row order)."""
        return self._rows(0, np.asarray(list(frames), dtype=np.int64))

    def _rows(self, column: int, values: np.ndarray) -> "Observations":
        out = Observations(duplicate_ids=dict(self.duplicate_ids))
        for cam in self.keys:
            keep = np.isin(self.keys[cam][:, column], values)
            out.keys[cam], out.xy[cam], out.score[cam] = (self.keys[cam][keep], self.xy[cam][keep],
                                                          self.score[cam][keep])
        return out


def mapping_frames(obs: Observations, max_frames: int | None) -> np.ndarray | None:
    """The frames whose joints go into the COLMAP database: None (all) when at most ``max_frames``
    frames have matched people in two or more cameras, else ``max_frames`` of those, evenly spread
    over the recording. The cameras are static, so a spread subset constrains them as well as
    every frame does, while the mapper's cost grows with every frame's joints (new 3D points)."""
    frames, counts = np.unique(np.concatenate([np.unique(k[:, 0]) for k in obs.keys.values()] or
                                              [np.zeros(0, np.int64)]), return_counts=True)
    shared = frames[counts >= 2]
    if max_frames is None or len(shared) <= max_frames:
        return None
    return shared[np.unique(np.linspace(0, len(shared) - 1, int(max_frames)).round().astype(int))]


def min_score_per_joint(min_score) -> np.ndarray:
    """A float or 17 floats -> [17] thresholds."""
    arr = np.broadcast_to(np.asarray(min_score, dtype=float), (skeleton.NUM_JOINTS,)).copy()
    return arr


def build_observations(scene: Scene, identities: dict[tuple[str, int], np.ndarray],
                       joints=tuple(range(skeleton.NUM_JOINTS)), min_score=0.3) -> Observations:
    """Collect every matched joint with score >= its threshold, per camera.

    identities: {(camera, frame): [P] id per pose entry, -1 = unmatched}. A (camera, frame) whose
    id list length differs from the number of people is skipped with a warning. When one id occurs
    twice in one view, both entries are dropped (the match is ambiguous).
    """
    thresholds = min_score_per_joint(min_score)
    joints = np.asarray(sorted(set(int(j) for j in joints)), dtype=int)
    obs = Observations()
    mismatched = 0
    for cam in scene.camera_names:
        rows_k, rows_xy, rows_s = [], [], []
        dup = 0
        for frame, pf in sorted(scene.poses.get(cam, {}).items()):
            ids = identities.get((cam, frame))
            if ids is None or len(pf) == 0:
                continue
            ids = np.asarray(ids, dtype=int)
            if len(ids) != len(pf):
                mismatched += 1
                continue
            valid = ids >= 0
            uniq, counts = np.unique(ids[valid], return_counts=True)
            repeated = uniq[counts > 1]
            if len(repeated):
                dup += int(np.isin(ids, repeated).sum())
                valid &= ~np.isin(ids, repeated)
            for p in np.flatnonzero(valid):
                kp = pf.keypoints[p]
                ok = (kp[joints, 2] >= thresholds[joints]) & (kp[joints, 2] > 0)
                ok &= np.isfinite(kp[joints, :2]).all(axis=1)
                js = joints[ok]
                if len(js) == 0:
                    continue
                rows_k.append(np.stack([np.full(len(js), frame), np.full(len(js), ids[p]), js], 1))
                rows_xy.append(kp[js, :2])
                rows_s.append(kp[js, 2])
        if rows_k:
            keys = np.concatenate(rows_k).astype(np.int64)
            order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
            obs.keys[cam] = keys[order]
            obs.xy[cam] = np.concatenate(rows_xy)[order].astype(float)
            obs.score[cam] = np.concatenate(rows_s)[order].astype(float)
        else:
            obs.keys[cam] = np.zeros((0, 3), np.int64)
            obs.xy[cam] = np.zeros((0, 2))
            obs.score[cam] = np.zeros(0)
        if dup:
            obs.duplicate_ids[cam] = dup
            logger.warning("camera %s: %d pose entries dropped because their id occurs twice in one frame",
                           cam, dup)
    if mismatched:
        logger.warning("%d (camera, frame) entries skipped: the number of ids differs from the number of "
                       "people in the pose file", mismatched)
    return obs


def match_pair(obs: Observations, cam_a: str, cam_b: str) -> np.ndarray:
    """Row indices [M x 2] (row in cam_a, row in cam_b) of the keys both cameras have."""
    _, ia, ib = np.intersect1d(obs.packed(cam_a), obs.packed(cam_b), assume_unique=True,
                               return_indices=True)
    return np.stack([ia, ib], axis=1).astype(np.uint32)


def all_matches(obs: Observations, min_num_matches: int = 1) -> dict[tuple[str, str], np.ndarray]:
    """{(cam_a, cam_b): [M x 2] rows} for every pair (scene order) with >= min_num_matches keys."""
    cams = obs.cameras
    packed = {c: obs.packed(c) for c in cams}
    out = {}
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            _, ia, ib = np.intersect1d(packed[a], packed[b], assume_unique=True, return_indices=True)
            if len(ia) >= max(1, min_num_matches):
                out[(a, b)] = np.stack([ia, ib], axis=1).astype(np.uint32)
    return out


def thinnest_spread_px(xy: np.ndarray) -> float:
    """Standard deviation of points [N x 2] across their thinnest direction: 0 when they all lie on
    one point or one line, where no two-view geometry is defined (the mapper can then run forever)."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    if len(xy) < 3:
        return 0.0
    return float(np.sqrt(max(np.linalg.eigvalsh(np.cov(xy.T))[0], 0.0)))
