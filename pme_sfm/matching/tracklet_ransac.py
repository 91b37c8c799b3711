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
from pme_sfm.matching.tracking import Tracklet
from pme_sfm.scene import Camera

logger = logging.getLogger(__name__)


@dataclass
class TrackletPairGeometry(PairGeometry):
    """A ``geometry.PairGeometry`` (E, R, t: cam_b_from_cam_a, |t| = 1) found by the tracklet-pair RANSAC.

    num_inliers: joint correspondences within the RANSAC threshold of E.
    inlier_ratio: num_inliers / the correspondences E was refined on.
    num_inlier_pairs: tracklet pairs (or labelled person pairs) that agree with E.
    correspondence_key: identifies the labelled correspondences it was estimated from.
    """

    num_inliers: int = 0
    inlier_ratio: float = 0.0
    num_inlier_pairs: int = 0
    correspondence_key: int = 0  # hash of the correspondences it was refined on (reuse across rounds)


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


def track_maps(tracks: dict[str, list[Tracklet]]):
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
    group_frame: np.ndarray  # [G] frame of each group
    key: int = 0             # hash of the (frame, det_a, det_b) it was collected from

    def score_bound(self) -> int:
        """The most common frames any E can make agree when each detection has one partner: per frame,
        the smaller of the numbers of distinct tracklets of a and of b in it."""
        pa = np.array([p[0] if isinstance(p, tuple) else p for p in self.pairs])[self.group_pair]
        pb = np.array([p[1] if isinstance(p, tuple) else p for p in self.pairs])[self.group_pair]
        frames = np.unique(self.group_frame, return_inverse=True)[1]
        na = np.bincount(np.unique(np.c_[frames, pa], axis=0)[:, 0])
        nb = np.bincount(np.unique(np.c_[frames, pb], axis=0)[:, 0], minlength=len(na))
        return int(np.minimum(na, nb[:len(na)]).sum())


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
    xa, xb, group, group_pair, pair_groups, slices, pairs, frames = [], [], [], [], [], [], [], []
    n = g = 0
    for pid, triples in zip(pair_ids, detection_pairs):
        if not triples:
            continue
        # the pair's detections stacked [T x 17 (x 2)], then its frames' common joints at once
        views_a = [norm[(cam_a, f)] for f, _, _ in triples]
        views_b = [norm[(cam_b, f)] for f, _, _ in triples]
        seen = (np.stack([v[1][da] for v, (_, da, _) in zip(views_a, triples)])
                & np.stack([v[1][db] for v, (_, _, db) in zip(views_b, triples)]))
        counts = seen.sum(1)
        kept = counts >= conf["min_common_joints"]
        n_groups = int(kept.sum())
        if not n_groups:
            continue
        kept_index = np.flatnonzero(kept)
        both = seen[kept]
        xa.append(np.stack([views_a[i][0][triples[i][1]] for i in kept_index])[both])
        xb.append(np.stack([views_b[i][0][triples[i][2]] for i in kept_index])[both])
        group.append(np.repeat(np.arange(g, g + n_groups), counts[kept]))
        group_pair += [len(pairs)] * n_groups
        frames += [triples[i][0] for i in kept_index]
        start = n
        g += n_groups; n += int(counts[kept].sum())
        slices.append(slice(start, n)); pairs.append(pid); pair_groups.append(n_groups)
    if not pairs:
        return None
    return _PairCorrespondences(np.concatenate(xa), np.concatenate(xb), np.concatenate(group),
                                np.array(group_pair), np.array(pair_groups), slices, pairs, np.array(frames),
                                hash(tuple(map(tuple, detection_pairs))))


def _spread(sel: np.ndarray, max_points: int) -> np.ndarray:
    """At most ``max_points`` of the indices ``sel``, evenly spaced (deterministic)."""
    if len(sel) <= max_points:
        return sel
    return sel[np.linspace(0, len(sel) - 1, max_points).round().astype(int)]


def _rotation(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector w [3] (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3) + skew(w)
    k = skew(w / angle)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _refine_pose(xa, xb, R, t, fa, fb, scale_px, max_iterations: int = 20):
    """Robust least squares of the symmetric epipolar distance (px) over R, t (|t| = 1).

    Levenberg-Marquardt on the soft-L1 cost (scale ``scale_px``) by reweighted Gauss-Newton steps, over
    a rotation update (3) and a step of t in its tangent plane (2); the Jacobian by forward differences."""
    def pose(d, R0, t0, basis):
        t1 = t0 + basis @ d[3:]
        return _rotation(d[:3]) @ R0, t1 / np.linalg.norm(t1)

    def residuals(R1, t1):
        return symmetric_epipolar_px(skew(t1) @ R1, xa, xb, fa, fb)

    def cost(r):
        return float(np.sum(2 * scale_px ** 2 * (np.sqrt(1 + (r / scale_px) ** 2) - 1)))

    R0, t0 = np.asarray(R, float), np.asarray(t, float) / np.linalg.norm(t)
    r0 = residuals(R0, t0)
    Rk, tk, rk, ck, lam = R0, t0, r0, cost(r0), 1e-3
    for _ in range(max_iterations):
        basis = np.linalg.svd(tk[None])[2][1:].T  # [3 x 2] orthogonal to t
        h = 1e-6
        steps = [pose(h * e, Rk, tk, basis) for e in np.eye(5)]
        # the 5 residual vectors in one call (elementwise: the same numbers as 5 calls)
        J = np.ascontiguousarray(((symmetric_epipolar_px(np.stack([skew(t1) @ R1 for R1, t1 in steps]),
                                                         xa[None], xb[None], fa, fb) - rk) / h).T)
        w = 1 / np.sqrt(1 + (rk / scale_px) ** 2)  # IRLS weight of the soft-L1 loss
        A, g = J.T @ (w[:, None] * J), J.T @ (w * rk)
        for _ in range(10):
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            Rn, tn = pose(step, Rk, tk, basis)
            rn = residuals(Rn, tn)
            cn = cost(rn)
            if cn < ck:
                break
            lam *= 10
        else:
            break
        # converged: the cost barely moves (relative, or at 1e-6 px per residual) or the step is tiny
        done = ck - cn < max(1e-6 * ck, 1e-12 * len(rk)) or np.abs(step).max() < 1e-9
        Rk, tk, rk, ck, lam = Rn, tn, rn, cn, max(lam / 10, 1e-9)
        if done:
            break
    # the refinement must not make things worse (it can only fail on degenerate input)
    if np.sum(np.minimum(rk, 3 * scale_px)) > np.sum(np.minimum(r0, 3 * scale_px)):
        return R0, t0
    return Rk, tk


def _agreement(E, corr: _PairCorrespondences, fa, fb, conf, subset: np.ndarray | None = None):
    """Per tracklet pair: the fraction of its common frames that agree with E [T];
    per (pair, frame) group: whether it agrees [G]. subset: the correspondences to use (None = all)."""
    xa, xb, group = (corr.xa, corr.xb, corr.group) if subset is None else \
        (corr.xa[subset], corr.xb[subset], corr.group[subset])
    d = symmetric_epipolar_px(E, xa, xb, fa, fb)
    n_groups = len(corr.group_pair)
    frame_mean = (np.bincount(group, weights=d, minlength=n_groups)
                  / np.maximum(np.bincount(group, minlength=n_groups), 1))
    good = frame_mean < conf["agree_threshold_px"]
    fraction = np.bincount(corr.group_pair, weights=good.astype(float),
                           minlength=len(corr.pairs)) / corr.pair_groups
    return fraction, good


def _search_subset(corr: _PairCorrespondences, per_group: int = 4) -> np.ndarray:
    """At most ``per_group`` correspondences of each (pair, frame) group, spread over its joints: the
    hypotheses are ranked on these (3x fewer distances), the winner is refined on all."""
    starts = np.r_[0, np.flatnonzero(np.diff(corr.group)) + 1]
    sizes = np.diff(np.r_[starts, len(corr.group)])
    rank = np.arange(len(corr.group)) - np.repeat(starts, sizes)
    size = np.repeat(sizes, sizes)
    return np.flatnonzero((rank == 0) | ((rank * per_group) // size != ((rank - 1) * per_group) // size))


def _search(corr: _PairCorrespondences, conf, hypotheses, fa, fb):
    """The hypothesis whose E makes the most common frames agree: (E, score) or (None, -1).

    hypotheses: [(tracklet-pair indices, correspondence indices)]. A hypothesis made only of pairs that
    already agree with the best E is skipped (its E would be that one again). The search stops once the
    best E makes as many frames agree as any E can (``score_bound``), or, as RANSAC does, once the
    hypotheses tried would have held one of the best E's agreeing pairs with probability
    ``hypothesis_confidence`` (an inlier share w among the hypotheses: n >= log(1 - confidence) / log(1 - w))."""
    focal = (fa + fb) / 2
    best, best_score, best_agree = None, -1.0, np.zeros(len(corr.pairs), bool)
    bound = corr.score_bound()
    log_miss = np.log(1 - conf["hypothesis_confidence"])
    subset = _search_subset(corr)
    singles = sum(len(used) == 1 for used, _ in hypotheses)
    tried = 0
    for used, sel in hypotheses:
        if best is not None and best_agree[list(used)].all():
            continue
        tried += 1
        sel = _spread(sel, conf["max_fit_points"])
        E, _ = find_essential(corr.xa[sel], corr.xb[sel], conf["ransac_threshold_px"] / focal, 0.999,
                              conf["ransac_iterations"], min_points=8, method="usac")
        if E is None:
            continue
        agree = _agreement(E, corr, fa, fb, conf, subset)[0] >= conf["agree_min_fraction"]
        # score = common frames of agreeing pairs: long consistent overlaps count most
        score = float(corr.pair_groups[agree].sum())
        if score > best_score:
            best, best_score, best_agree = E, score, agree
        inlier_share = min(best_agree[:len(corr.pairs)].sum() / max(singles, 1), 1.0)
        if best_score >= bound or (inlier_share >= 1.0 or
                                   (inlier_share > 0 and tried >= log_miss / np.log(1 - inlier_share))):
            break
    return best, best_score


def _fit_pair(cam_a: Camera, cam_b: Camera, corr: _PairCorrespondences, conf, hypotheses,
              method: str = "usac") -> TrackletPairGeometry | None:
    """RANSAC over hypotheses (``_search``), then refined on the correspondences of the agreeing pairs.
    method: the essential-matrix RANSAC of the refits (``geometry.find_essential``)."""
    import cv2

    fa, fb = focal_px(cam_a), focal_px(cam_b)
    focal = (fa + fb) / 2
    if len(hypotheses) == 1:  # one hypothesis (labelled correspondences): fitted as the refits are
        used, sel = hypotheses[0]
        E = find_essential(corr.xa[_spread(sel, conf["max_fit_points"])], corr.xb[_spread(sel, conf["max_fit_points"])],
                           conf["ransac_threshold_px"] / focal, 0.999, conf["ransac_iterations"], min_points=8,
                           method=method)[0]
    else:
        E = _search(corr, conf, hypotheses, fa, fb)[0]
    if E is None:
        return None
    sel = None
    for _ in range(max(conf["refine_iterations"], 1)):
        fraction, good = _agreement(E, corr, fa, fb, conf)
        agree = fraction >= conf["agree_min_fraction"]
        if agree.sum() < conf["min_agreeing_pairs"]:
            return None
        # refit on the agreeing frames of the agreeing pairs only
        sel_new = np.flatnonzero(agree[corr.group_pair[corr.group]] & good[corr.group])
        fit = _spread(sel_new, 5 * conf["max_fit_points"])
        E_new, _ = find_essential(corr.xa[fit], corr.xb[fit], conf["ransac_threshold_px"] / focal, 0.999,
                                  min_points=8, method=method)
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
    return TrackletPairGeometry(E=E, R=R, t=t, num_inliers=len(inl), inlier_ratio=len(inl) / len(sel),
                                num_inlier_pairs=int(agree.sum()), correspondence_key=corr.key)


def _hypotheses(corr: _PairCorrespondences, conf) -> list[tuple[tuple[int, ...], np.ndarray]]:
    """(tracklet pairs, correspondence indices) to fit E on: single tracklet pairs (longest overlap first),
    then unions of two pairs of distinct people (a person standing still alone is a nearly
    degenerate structure; two people apart constrain E much better)."""
    order = np.argsort(-corr.pair_groups, kind="stable")
    span = [np.arange(corr.pair_slices[p].start, corr.pair_slices[p].stop) for p in range(len(corr.pairs))]
    hyps = [((int(p),), span[p]) for p in order[:conf["max_hypotheses"]]]
    top = order[:conf["max_pair_hypotheses"]]
    for p, q in itertools.combinations(top, 2):
        (ia, ib), (ja, jb) = corr.pairs[p], corr.pairs[q]
        if ia != ja and ib != jb:
            half = conf["max_fit_points"] // 2
            hyps.append(((int(p), int(q)), np.concatenate([_spread(span[p], half), _spread(span[q], half)])))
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
