"""The tracklet-pair RANSAC of the geometric matching (``geometric.estimate_pair_geometries``): per
camera pair, one essential matrix whose hypotheses are pairs of long single-view tracks overlapping
in time, scored by the other tracklet pairs that agree with it (symmetric epipolar distance).

Pure: no I/O. Deterministic. The options are ``geometric.default_conf``.
"""
from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import numpy as np

from pme_sfm import skeleton
from pme_sfm.geometry import PairGeometry, find_essential, skew, symmetric_epipolar_px
from pme_sfm.matching.tracking import Track
from pme_sfm.scene import Camera

logger = logging.getLogger(__name__)


@dataclass
class TrackletPairGeometry(PairGeometry):
    """A ``geometry.PairGeometry`` (E, R, t: cam_b_from_cam_a, |t| = 1) found by the tracklet-pair RANSAC.

    num_inliers: joint correspondences within the RANSAC threshold of E.
    inlier_ratio: num_inliers / the correspondences E was refined on.
    num_inlier_pairs: tracklet pairs (or labelled person pairs) that agree with E.
    """

    num_inliers: int = 0
    inlier_ratio: float = 0.0
    num_inlier_pairs: int = 0


def joint_mask(conf: dict) -> np.ndarray:
    """[17] bool: the joints used (body joints, and the face's with ``use_face_joints``)."""
    mask = np.zeros(skeleton.NUM_JOINTS, bool)
    mask[list(range(skeleton.NUM_JOINTS) if conf["use_face_joints"] else skeleton.BODY_JOINTS)] = True
    return mask


def focal_px(camera: Camera) -> float:
    """Mean of fx and fy (turns normalised distances into pixels)."""
    K = camera.K
    return float((K[0, 0] + K[1, 1]) / 2)


def normalise_keypoints(camera: Camera, kps: np.ndarray, min_score: float, joints: np.ndarray):
    """Keypoints [P x 17 x 3] -> normalised xy [P x 17 x 2] and usable-joint mask [P x 17]."""
    kps = np.asarray(kps, float)
    if kps.size == 0:
        kps = kps.reshape(0, skeleton.NUM_JOINTS, 3)
    if kps.ndim != 3 or kps.shape[1:] != (skeleton.NUM_JOINTS, 3):
        raise ValueError(f"{kps.shape=} but expected (P, {skeleton.NUM_JOINTS}, 3) COCO-17 keypoints.")
    xy = camera.undistort_to_normalized(kps[..., :2].reshape(-1, 2)).reshape(len(kps), skeleton.NUM_JOINTS, 2)
    seen = (kps[..., 2] > min_score) & joints[None]
    return xy, seen


class NormalisedKeypoints:
    """Normalised keypoints of every detection, computed once: [(cam, frame)] -> (xy, seen)."""

    def __init__(self, cameras, poses, conf):
        joints = joint_mask(conf)
        self.data = {}
        for cam, frames in poses.items():
            if cam not in cameras:
                continue
            for f, pf in frames.items():
                self.data[(cam, f)] = normalise_keypoints(cameras[cam], pf.keypoints, conf["min_joint_score"],
                                                 joints)

    def __getitem__(self, key):
        return self.data[key]


def track_maps(tracks: dict[str, list[Track]]):
    """{(cam, frame, det): track index in its camera} and per track {frame: det}."""
    owner, per_track = {}, {}
    for cam, tlist in tracks.items():
        for k, t in enumerate(tlist):
            per_track[(cam, k)] = dict(zip(t.frames, t.detections))
            for f, d in zip(t.frames, t.detections):
                owner[(cam, f, d)] = k
    return owner, per_track


@dataclass
class _PairCorrespondences:
    """All joint correspondences of all tracklet pairs of one camera pair, stacked."""

    xa: np.ndarray          # [N x 2] normalised
    xb: np.ndarray          # [N x 2]
    group: np.ndarray       # [N] index of the (tracklet pair, frame) the correspondence belongs to
    group_pair: np.ndarray  # [G] tracklet-pair index of each group
    pair_groups: np.ndarray  # [T] number of groups (common frames) per tracklet pair
    pair_slices: list        # per tracklet pair: slice into xa / xb
    pairs: list              # per tracklet pair: (track a, track b)


def _collect(cam_a, cam_b, tracks, norm, conf, detection_pairs=None) -> _PairCorrespondences | None:
    """Correspondences of (tracklet a, tracklet b) pairs with enough common frames.

    ``detection_pairs``: instead of tracklet pairs, a list of "pairs" each being a list of
    (frame, det_a, det_b) (labelled correspondences).
    """
    if detection_pairs is None:
        _, per_track = track_maps({cam_a: tracks[cam_a], cam_b: tracks[cam_b]})
        detection_pairs, pair_ids = [], []
        for i, j in itertools.product(range(len(tracks[cam_a])), range(len(tracks[cam_b]))):
            ma, mb = per_track[(cam_a, i)], per_track[(cam_b, j)]
            common = sorted(set(ma) & set(mb))
            if len(common) >= conf["min_common_frames"]:
                detection_pairs.append([(f, ma[f], mb[f]) for f in common])
                pair_ids.append((i, j))
    else:
        pair_ids = list(range(len(detection_pairs)))
    xa, xb, group, group_pair, pair_groups, slices, pairs = [], [], [], [], [], [], []
    n = g = 0
    for pid, triples in zip(pair_ids, detection_pairs):
        start, n_groups = n, 0
        for f, da, db in triples:
            (pa, sa), (pb, sb) = norm[(cam_a, f)], norm[(cam_b, f)]
            both = sa[da] & sb[db]
            k = int(both.sum())
            if k < conf["min_common_joints"]:
                continue
            xa.append(pa[da][both]); xb.append(pb[db][both])
            group.append(np.full(k, g)); group_pair.append(len(pairs))
            g += 1; n += k; n_groups += 1
        if n_groups:
            slices.append(slice(start, n)); pairs.append(pid); pair_groups.append(n_groups)
    if not pairs:
        return None
    return _PairCorrespondences(np.concatenate(xa), np.concatenate(xb), np.concatenate(group),
                                np.array(group_pair), np.array(pair_groups), slices, pairs)


def _spread(sel: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` of the indices ``sel``, evenly spaced (deterministic)."""
    if len(sel) <= max_points:
        return sel
    return sel[np.linspace(0, len(sel) - 1, max_points).round().astype(int)]


def _refine_pose(xa, xb, R, t, fa, fb, scale_px):
    """Robust least squares of the symmetric epipolar distance (px) over R, t (|t| = 1)."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    def residuals(x):
        E = skew(x[3:] / np.linalg.norm(x[3:])) @ Rotation.from_rotvec(x[:3]).as_matrix()
        return symmetric_epipolar_px(E, xa, xb, fa, fb)

    x0 = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t / np.linalg.norm(t)])
    sol = least_squares(residuals, x0, loss="soft_l1", f_scale=scale_px, max_nfev=100)
    # the refinement must not make things worse (it can only fail on degenerate input)
    if np.sum(np.minimum(sol.fun, 3 * scale_px)) > np.sum(np.minimum(residuals(x0), 3 * scale_px)):
        return R, t / np.linalg.norm(t)
    return Rotation.from_rotvec(sol.x[:3]).as_matrix(), sol.x[3:] / np.linalg.norm(sol.x[3:])


def _agreement(E, corr: _PairCorrespondences, fa, fb, conf):
    """Per tracklet pair: the fraction of its common frames that agree with E [T];
    per (pair, frame) group: whether it agrees [G]."""
    d = symmetric_epipolar_px(E, corr.xa, corr.xb, fa, fb)
    n_groups = len(corr.group_pair)
    frame_mean = (np.bincount(corr.group, weights=d, minlength=n_groups)
                  / np.maximum(np.bincount(corr.group, minlength=n_groups), 1))
    good = frame_mean < conf["agree_threshold_px"]
    fraction = np.bincount(corr.group_pair, weights=good.astype(float),
                           minlength=len(corr.pairs)) / corr.pair_groups
    return fraction, good


def _fit_pair(cam_a: Camera, cam_b: Camera, corr: _PairCorrespondences, conf,
              hypotheses: list[np.ndarray]) -> TrackletPairGeometry | None:
    """RANSAC over hypotheses (each: indices of the correspondences E is fitted on)."""
    import cv2

    fa, fb = focal_px(cam_a), focal_px(cam_b)
    focal = (fa + fb) / 2
    best, best_score = None, -1.0
    for sel in hypotheses:
        sel = _spread(sel, conf["max_fit_points"])
        E, _ = find_essential(corr.xa[sel], corr.xb[sel], conf["ransac_threshold_px"] / focal, 0.999,
                              conf["ransac_iterations"], min_points=8)
        if E is None:
            continue
        agree = _agreement(E, corr, fa, fb, conf)[0] >= conf["agree_min_fraction"]
        # score = common frames of agreeing pairs: long consistent overlaps count most
        score = float(corr.pair_groups[agree].sum())
        if score > best_score:
            best, best_score = E, score
    if best is None:
        return None
    E, sel = best, None
    for _ in range(max(conf["refine_iterations"], 1)):
        fraction, good = _agreement(E, corr, fa, fb, conf)
        agree = fraction >= conf["agree_min_fraction"]
        if agree.sum() < conf["min_agreeing_pairs"]:
            return None
        # refit on the agreeing frames of the agreeing pairs only
        sel_new = np.flatnonzero(agree[corr.group_pair[corr.group]] & good[corr.group])
        fit = _spread(sel_new, 5 * conf["max_fit_points"])
        E_new, _ = find_essential(corr.xa[fit], corr.xb[fit], conf["ransac_threshold_px"] / focal, 0.999,
                                  min_points=8)
        if E_new is None:
            break
        E, sel = E_new, sel_new
    agree = _agreement(E, corr, fa, fb, conf)[0] >= conf["agree_min_fraction"]
    if sel is None or agree.sum() < conf["min_agreeing_pairs"]:
        return None
    d = symmetric_epipolar_px(E, corr.xa[sel], corr.xb[sel], fa, fb)
    inl = sel[d < conf["ransac_threshold_px"]]
    if len(inl) < 8:
        return None
    fit = _spread(inl, 5 * conf["max_fit_points"])
    _, R, t, _ = cv2.recoverPose(E, corr.xa[fit], corr.xb[fit])
    # RANSAC's E comes from a minimal sample: refine it on all agreeing correspondences
    fit = _spread(sel, 5 * conf["max_fit_points"])
    R, t = _refine_pose(corr.xa[fit], corr.xb[fit], R, t.ravel(), fa, fb, conf["ransac_threshold_px"])
    E = skew(t) @ R
    d = symmetric_epipolar_px(E, corr.xa[sel], corr.xb[sel], fa, fb)
    inl = sel[d < conf["ransac_threshold_px"]]
    agree = _agreement(E, corr, fa, fb, conf)[0] >= conf["agree_min_fraction"]
    return TrackletPairGeometry(E=E, R=R, t=t, num_inliers=len(inl),
                        inlier_ratio=len(inl) / len(sel), num_inlier_pairs=int(agree.sum()))


def estimate_all(cameras, poses, tracks, conf, norm, labels=None):
    """``geometric.estimate_pair_geometries`` on a checked ``conf`` and normalised keypoints ``norm``."""
    names = [c for c in cameras if c in poses]
    out = {}
    for cam_a, cam_b in itertools.combinations(names, 2):
        if labels is not None:
            corr = _collect(cam_a, cam_b, None, norm, conf, _labelled_pairs(cam_a, cam_b, poses, labels))
            pair_conf = {**conf, "min_agreeing_pairs": 1}  # one labelled person can suffice
        else:
            corr, pair_conf = _collect(cam_a, cam_b, tracks, norm, conf), conf
        if corr is None:
            logger.info("cameras %s-%s: no common tracklets", cam_a, cam_b)
            continue
        if labels is not None:
            # the labelled correspondences are trusted: one hypothesis made of all of them
            hyps = [np.arange(len(corr.xa))]
        else:
            hyps = _hypotheses(corr, conf)
        geom = _fit_pair(cameras[cam_a], cameras[cam_b], corr, pair_conf, hyps)
        if geom is None:
            logger.info("cameras %s-%s: no consistent epipolar geometry", cam_a, cam_b)
            continue
        logger.info("cameras %s-%s: %d agreeing pairs, %d inlier joints (%.0f%%)", cam_a, cam_b,
                    geom.num_inlier_pairs, geom.num_inliers, 100 * geom.inlier_ratio)
        out[(cam_a, cam_b)] = geom
    return out


def _hypotheses(corr: _PairCorrespondences, conf) -> list[np.ndarray]:
    """Correspondence index sets to fit E on: single tracklet pairs (longest overlap first),
    then unions of two pairs of distinct people (a person standing still alone is a nearly
    degenerate structure; two people apart constrain E much better)."""
    order = np.argsort(-corr.pair_groups, kind="stable")
    span = [np.arange(corr.pair_slices[p].start, corr.pair_slices[p].stop) for p in range(len(corr.pairs))]
    hyps = [span[p] for p in order[:conf["max_hypotheses"]]]
    top = order[:conf["max_pair_hypotheses"]]
    for p, q in itertools.combinations(top, 2):
        (ia, ib), (ja, jb) = corr.pairs[p], corr.pairs[q]
        if ia != ja and ib != jb:
            half = conf["max_fit_points"] // 2
            hyps.append(np.concatenate([_spread(span[p], half), _spread(span[q], half)]))
    return hyps


def _labelled_pairs(cam_a, cam_b, poses, labels):
    """Per person id, the (frame, det_a, det_b) where both cameras labelled that id."""
    per_id: dict[int, list] = {}
    for f in sorted(set(poses[cam_a]) & set(poses[cam_b])):
        ia, ib = labels.get((cam_a, f)), labels.get((cam_b, f))
        if ia is None or ib is None:
            continue
        for da, pid in enumerate(np.asarray(ia)):
            if pid < 0:
                continue
            hits = np.flatnonzero(np.asarray(ib) == pid)
            if len(hits) == 1:
                per_id.setdefault(int(pid), []).append((f, da, int(hits[0])))
    return [per_id[k] for k in sorted(per_id)]
