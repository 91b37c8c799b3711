"""Short-term single-view tracking (paper Sec. 3.1, "Short-term tracking").

People are associated between consecutive frames of one camera with the Hungarian
algorithm. The cost mixes the cosine distance of the appearance features (when the
frames carry them) with a geometric term: the mean distance of the joints both
detections see, in units of person size. The geometric term keeps tracking usable
when appearance is weak or absent (keypoint-only inputs such as Shelf).

Pure: no I/O. Deterministic: ties are broken by track age and detection order.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from pme_sfm.scene import PoseFrame

logger = logging.getLogger(__name__)

# Costs above this never match; a finite stand-in keeps linear_sum_assignment feasible.
_FORBIDDEN = 1e6


@dataclass
class Tracklet:
    """One person followed in one camera.

    frames:     frame indices, increasing.
    detections: for each frame, the index of the person entry in that frame's PoseFrame.
    """

    camera: str
    frames: list[int] = field(default_factory=list)
    detections: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.frames)


def person_boxes(keypoints: np.ndarray, min_score: float) -> np.ndarray:
    """Boxes [P x 4] (x0, y0, x1, y1) around the joints with score > min_score; NaN when none."""
    keypoints = np.asarray(keypoints, dtype=float)
    seen = (keypoints[..., 2] > min_score)[..., None]
    if not len(keypoints):
        return np.full((0, 4), np.nan)
    boxes = np.concatenate([np.where(seen, keypoints[..., :2], np.inf).min(1),
                            np.where(seen, keypoints[..., :2], -np.inf).max(1)], axis=1)
    boxes[~seen[..., 0].any(1)] = np.nan
    return boxes


def geometric_distance(kps_a: np.ndarray, kps_b: np.ndarray, min_score: float,
                       min_size_px: float, boxes: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Distance [Pa x Pb] between people of two frames, in units of person size.

    Mean distance of the joints both see (score > min_score); box-centre distance when
    they share no joint; inf when either has no joint. The size is the larger of the two
    box diagonals, floored at ``min_size_px`` so tiny or one-joint detections do not blow up.
    """
    kps_a, kps_b = np.asarray(kps_a, float), np.asarray(kps_b, float)
    out = np.full((len(kps_a), len(kps_b)), np.inf)
    if not len(kps_a) or not len(kps_b):
        return out
    # boxes: their person_boxes, when the caller has them already (each frame's are needed twice)
    box_a, box_b = boxes if boxes is not None else (person_boxes(kps_a, min_score), person_boxes(kps_b, min_score))
    diag_a = np.hypot(box_a[:, 2] - box_a[:, 0], box_a[:, 3] - box_a[:, 1])
    diag_b = np.hypot(box_b[:, 2] - box_b[:, 0], box_b[:, 3] - box_b[:, 1])
    seen_a, seen_b = kps_a[:, :, 2] > min_score, kps_b[:, :, 2] > min_score
    # [Pa x Pb x J] joint distances
    dist = np.linalg.norm(kps_a[:, None, :, :2] - kps_b[None, :, :, :2], axis=-1)
    both = seen_a[:, None, :] & seen_b[None, :, :]
    n_both = both.sum(-1)
    joint_mean = np.where(both, dist, 0.0).sum(-1) / np.maximum(n_both, 1)
    centre_a = (box_a[:, :2] + box_a[:, 2:]) / 2
    centre_b = (box_b[:, :2] + box_b[:, 2:]) / 2
    centre_dist = np.linalg.norm(centre_a[:, None] - centre_b[None], axis=-1)
    size = np.maximum(np.fmax(diag_a[:, None], diag_b[None, :]), min_size_px)
    raw = np.where(n_both > 0, joint_mean, centre_dist)
    valid = np.isfinite(raw)
    out[valid] = raw[valid] / size[valid]
    return out


def cosine_distance(feat_a: np.ndarray, feat_b: np.ndarray) -> np.ndarray:
    """1 - cosine similarity, [Pa x Pb], in [0, 2]."""
    a = np.asarray(feat_a, float)
    b = np.asarray(feat_b, float)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return 1.0 - a @ b.T


def track_camera(frames: dict[int, PoseFrame], camera: str, image_diag_px: float,
                 max_length: int | None = 10, appearance_weight: float = 0.5,
                 geometry_weight: float = 0.5, max_cost: float = 0.5, max_gap_frames: int = 1,
                 max_geometric_distance: float = 0.75, min_score: float = 0.1,
                 min_size_frac: float = 0.02) -> list[Tracklet]:
    """Split the detections of one camera into short tracks.

    frames: {frame index: PoseFrame} of the camera (frames may be missing).
    image_diag_px: the image diagonal; ``min_size_frac`` of it floors the person size.
    max_length: at most this many frames per track (paper: T = 10); None = unlimited.
    appearance_weight, geometry_weight: the cost is their weighted mean of cosine distance
        and geometric distance (person sizes) when both frames carry features, else the
        geometric distance alone.
    max_cost: matches above this cost are refused.
    max_gap_frames: a track may skip this many frames without its person (0 = consecutive only).
    max_geometric_distance: refuse matches whose geometric distance (person sizes) exceeds
        this, whatever the appearance says (people do not jump).
    min_score: joints with score <= min_score are ignored.

    Returns tracks sorted by (first frame, first detection). Every detection is in exactly
    one track (possibly of length 1).
    """
    _check_tracking_args(max_length, max_gap_frames, image_diag_px, appearance_weight, geometry_weight)
    min_size_px = min_size_frac * image_diag_px
    weights = (appearance_weight, geometry_weight)
    done: list[Tracklet] = []
    # Open tracks with the keypoints / feature of their last detection.
    open_tracks: list[Tracklet] = []
    last_kps: list[np.ndarray] = []
    last_box: list[np.ndarray] = []
    last_feat: list[np.ndarray | None] = []
    for f in sorted(frames):
        pf = frames[f]
        kps = np.asarray(pf.keypoints, float).reshape(-1, pf.keypoints.shape[-2], 3) \
            if len(pf) else np.zeros((0, 17, 3))
        boxes = person_boxes(kps, min_score)
        # Retire tracks that are full or whose gap became too long.
        keep = [i for i, tr in enumerate(open_tracks)
                if not ((max_length is not None and len(tr) >= max_length) or f - tr.frames[-1] - 1 > max_gap_frames)]
        kept = set(keep)
        done.extend(tr for i, tr in enumerate(open_tracks) if i not in kept)
        open_tracks = [open_tracks[i] for i in keep]
        last_kps = [last_kps[i] for i in keep]
        last_box = [last_box[i] for i in keep]
        last_feat = [last_feat[i] for i in keep]
        assigned = np.full(len(kps), -1)
        if open_tracks and len(kps):
            assigned = _assign(np.stack(last_kps), last_feat, kps, pf.features, weights, max_cost,
                               max_geometric_distance, min_score, min_size_px, (np.stack(last_box), boxes))
        for d in range(len(kps)):
            feat_d = None if pf.features is None else np.asarray(pf.features[d], float)
            r = assigned[d]
            if r >= 0:
                open_tracks[r].frames.append(int(f))
                open_tracks[r].detections.append(d)
                last_kps[r], last_feat[r], last_box[r] = kps[d], feat_d, boxes[d]
            else:
                open_tracks.append(Tracklet(camera=camera, frames=[int(f)], detections=[d]))
                last_kps.append(kps[d])
                last_box.append(boxes[d])
                last_feat.append(feat_d)
    done.extend(open_tracks)
    done.sort(key=lambda t: (t.frames[0], t.detections[0]))
    logger.debug("camera %s: %d tracks from %d frames", camera, len(done), len(frames))
    return done


def _check_tracking_args(max_length, max_gap_frames, image_diag_px, appearance_weight, geometry_weight) -> None:
    if max_length is not None and max_length < 1:
        raise ValueError(f"{max_length=} but expected None or an integer >= 1.")
    if max_gap_frames < 0:
        raise ValueError(f"{max_gap_frames=} but expected >= 0.")
    if not image_diag_px > 0:
        raise ValueError(f"{image_diag_px=} but expected a positive image diagonal in pixels.")
    if appearance_weight < 0 or geometry_weight < 0 or appearance_weight + geometry_weight <= 0:
        raise ValueError(f"{appearance_weight=}, {geometry_weight=}: expected non-negative weights "
                         "with a positive sum.")


def _assign(prev: np.ndarray, prev_feat: list, kps: np.ndarray, features, weights: tuple[float, float],
            max_cost: float, max_geometric_distance: float, min_score: float, min_size_px: float,
            boxes: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The open track (row of ``prev``) each detection of the frame continues, -1 = a new track.
    boxes: the person_boxes of ``prev`` and ``kps``."""
    appearance_weight, geometry_weight = weights
    geo = geometric_distance(prev, kps, min_score, min_size_px, boxes)
    cost = geo.copy()
    with_feature = [i for i, fv in enumerate(prev_feat) if fv is not None]
    if features is not None and appearance_weight > 0 and with_feature:
        app = cosine_distance(np.stack([prev_feat[i] for i in with_feature]), np.asarray(features, float))
        cost[with_feature] = ((appearance_weight * app + geometry_weight * geo[with_feature])
                              / (appearance_weight + geometry_weight))
    allowed = np.isfinite(cost) & (cost <= max_cost) & (geo <= max_geometric_distance)
    rows, cols = linear_sum_assignment(np.where(allowed, cost, _FORBIDDEN))
    assigned = np.full(len(kps), -1)
    for r, c in zip(rows, cols):
        if allowed[r, c]:
            assigned[c] = r
    return assigned
