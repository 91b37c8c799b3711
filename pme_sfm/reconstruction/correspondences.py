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
    shared = shared_frames(obs)
    if max_frames is None or len(shared) <= max_frames:
        return None
    return evenly_spread(shared, max_frames)


def shared_frames(obs: Observations) -> np.ndarray:
    """The frames with matched people in two or more cameras, sorted."""
    frames, counts = np.unique(np.concatenate([np.unique(k[:, 0]) for k in obs.keys.values()] or
                                              [np.zeros(0, np.int64)]), return_counts=True)
    return frames[counts >= 2]


def evenly_spread(frames: np.ndarray, count: int) -> np.ndarray:
    """``count`` of ``frames`` (sorted), evenly spread from the first to the last."""
    return frames[np.unique(np.linspace(0, len(frames) - 1, int(count)).round().astype(int))]


def adjustment_frames(obs: Observations, mapping_subset: np.ndarray | None, max_frames: int | None):
    """The frames of the final bundle adjustment (``final_adjustment``): ``max_frames`` of the frames with people
    in two or more cameras, evenly spread (all of them when fewer); None when there is none to do (the mapper saw
    every frame, the option is off, or it would hold no more frames than the mapper saw)."""
    if mapping_subset is None or max_frames is None:
        return None
    shared = shared_frames(obs)
    if min(max_frames, len(shared)) <= len(mapping_subset):
        return None
    return shared if len(shared) <= max_frames else evenly_spread(shared, max_frames)


def min_score_per_joint(min_score) -> np.ndarray:
    """A float or 17 floats -> [17] thresholds."""
    arr = np.broadcast_to(np.asarray(min_score, dtype=float), (skeleton.NUM_JOINTS,)).copy()
    return arr


def _matched_entries(detections: dict, identities: dict, cam: str, frame_range=None):
    """The pose entries of one camera (in ``frame_range`` [first, end) if given) that have an id list
    of the right length, stacked: (frames [E], ids [E], keypoints [E x 17 x 3], number of (camera,
    frame) skipped for a wrong length)."""
    first, end = frame_range if frame_range is not None else (-1, float("inf"))
    frames, ids, kps, mismatched = [], [], [], 0
    for frame, pf in sorted(detections.items()):
        frame_ids = identities.get((cam, frame))
        if frame_ids is None or len(pf) == 0 or not first <= frame < end:
            continue
        if len(frame_ids) != len(pf):
            mismatched += 1
            continue
        frames.append(np.full(len(pf), frame, np.int64))
        ids.append(np.asarray(frame_ids, dtype=int))
        kps.append(pf.keypoints)
    if not frames:
        return np.zeros(0, np.int64), np.zeros(0, int), np.zeros((0, skeleton.NUM_JOINTS, 3)), mismatched
    return np.concatenate(frames), np.concatenate(ids), np.concatenate(kps), mismatched


def _repeated_in_frame(frames: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """[E] True for the entries with an id >= 0 that another entry of the same frame also has."""
    valid = ids >= 0
    packed = (frames[valid] << _PERSON_BITS) | ids[valid]
    _, inverse, counts = np.unique(packed, return_inverse=True, return_counts=True)
    out = np.zeros(len(ids), bool)
    out[valid] = counts[inverse] > 1
    return out


def build_observations(scene: Scene, identities: dict[tuple[str, int], np.ndarray],
                       joints=tuple(range(skeleton.NUM_JOINTS)), min_score=0.3, frame_range=None,
                       warn: bool = True) -> Observations:
    """Collect every matched joint with score >= its threshold, per camera (of the frames in
    ``frame_range`` = (first, end) when given).

    identities: {(camera, frame): [P] id per pose entry, -1 = unmatched}. A (camera, frame) whose
    id list length differs from the number of people is skipped with a warning (``warn``). When one
    id occurs twice in one view, both entries are dropped (the match is ambiguous).
    """
    thresholds = min_score_per_joint(min_score)
    joints = np.asarray(sorted(set(int(j) for j in joints)), dtype=int)
    obs = Observations()
    mismatched = 0
    for cam in scene.camera_names:
        frames, ids, kps, skipped = _matched_entries(scene.poses.get(cam, {}), identities, cam, frame_range)
        mismatched += skipped
        repeated = _repeated_in_frame(frames, ids)
        keep = (ids >= 0) & ~repeated
        kp = kps[keep][:, joints]                                      # [E' x J' x 3]
        ok = (kp[..., 2] >= thresholds[joints]) & (kp[..., 2] > 0) & np.isfinite(kp[..., :2]).all(-1)
        entry, col = np.nonzero(ok)                                    # entry by entry, joints ascending
        keys = np.stack([frames[keep][entry], ids[keep][entry], joints[col]], 1).astype(np.int64)
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
        obs.keys[cam] = keys[order]
        obs.xy[cam] = kp[entry, col, :2][order].astype(float)
        obs.score[cam] = kp[entry, col, 2][order].astype(float)
        if repeated.any():
            obs.duplicate_ids[cam] = dup = int(repeated.sum())
            if warn:
                logger.warning("camera %s: %d pose entries dropped because their id occurs twice in one frame",
                               cam, dup)
    if mismatched and warn:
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
