"""The 3D people of a reconstruction, from the posed cameras (no I/O): triangulation, left/right
repair, and per-person clean-up over the sequence.

Skeletons are ``{frame: {person id: [17 x 3]}}`` (COCO-17, NaN = missing). The order of work
(``reconstruct`` calls it in this order):

- ``triangulate_skeletons``: robust DLT of every joint (``triangulate_keys``) from the adjusted
  poses, after relabelling joints whose left/right label is swapped in a view
  (``fix_left_right_swaps``); COLMAP's model points replace the DLT where given;
- ``reject_bone_outliers``: a person's bones keep their length; a joint that makes its bones far
  longer or shorter than that person's median over the sequence was triangulated from a wrong
  detection (two views agreeing on a wrong wrist, a swapped or drifting joint) and is removed, so
  that ``interpolate_gaps`` refills it from the neighbouring frames;
- ``median_filter``: a centred running median of each joint over a few frames, which removes
  single-frame jumps that survive the bone test without delaying the motion;
- ``bone_length_cv``: how rigid the people are (the reconstruction's sanity check).

The clean-up steps work in any units: every test is relative (a bone against the person's own
median length) or in frames.
"""
from __future__ import annotations

import numpy as np

from pme_sfm import skeleton
from pme_sfm.geometry import triangulate_dlt
from pme_sfm.reconstruction.correspondences import Observations, pack_keys, unpack_keys
from pme_sfm.scene import Camera

# ----------------------------------------------------------------------------- triangulation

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
                     poses: dict[str, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                     min_angle_deg: float):
    """DLT-triangulate every key seen by >= 2 posed cameras.

    Returns (packed keys [N], points [N x 3] NaN when rejected, views [N x C] bool, camera names).
    """
    names = [c for c in obs.cameras if c in poses]
    allk, uv, valid, score = gather_views(obs, cameras, names, with_scores=True)
    if len(names) < 2 or len(allk) == 0:
        return allk, np.full((len(allk), 3), np.nan), valid, names
    P = np.stack([np.c_[poses[c][0], poses[c][1]] for c in names])
    focal = np.array([0.5 * (cameras[c].K[0, 0] + cameras[c].K[1, 1]) for c in names])
    X = np.full((len(allk), 3), np.nan)
    used = np.zeros_like(valid)
    chunk = 20000  # bounds the memory of the batched SVD
    for s in range(0, len(allk), chunk):
        X[s:s + chunk], used[s:s + chunk], _ = triangulate_dlt(P, uv[s:s + chunk], valid[s:s + chunk],
                                                               focal, max_error_px, min_angle_deg,
                                                               weights=score[s:s + chunk])
    return allk, X, used, names


def triangulate_skeletons(obs: Observations, cameras: dict[str, Camera],
                          poses: dict[str, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                          min_angle_deg: float, fix_left_right: bool = True,
                          model_points: dict[int, np.ndarray] | None = None) -> tuple[dict, dict]:
    """{frame: {id: [17 x 3]}} in the poses' frame: robust DLT of every joint from the adjusted poses
    (after relabelling left/right swaps with ``fix_left_right``); ``model_points`` ({packed key:
    xyz}, e.g. COLMAP's points) replace the DLT where given. Returns (skeletons, counts)."""
    allk, X, _, _ = triangulate_keys(obs, cameras, poses, max_error_px, min_angle_deg)
    swaps: dict[str, int] = {}
    if fix_left_right:
        ok = np.isfinite(X).all(1)
        obs, swaps = fix_left_right_swaps(obs, cameras, poses, dict(zip(allk[ok], X[ok])), max_error_px)
        if sum(swaps.values()):
            allk, X, _, _ = triangulate_keys(obs, cameras, poses, max_error_px, min_angle_deg)
    source = np.where(np.isfinite(X).all(1), 2, 0)  # 2 = DLT
    if model_points:
        mk = np.fromiter(model_points, np.int64)
        idx = np.searchsorted(allk, mk)
        inside = (idx < len(allk)) & (allk[np.minimum(idx, len(allk) - 1)] == mk)
        pts = np.stack([model_points[k] for k in mk])
        X[idx[inside]] = pts[inside]
        source[idx[inside]] = 1  # 1 = model point
    keys = unpack_keys(allk)
    out: dict[int, dict[int, np.ndarray]] = {}
    for (f, p, j), x, s in zip(keys, X, source):
        if s == 0:
            continue
        out.setdefault(int(f), {}).setdefault(int(p), np.full((skeleton.NUM_JOINTS, 3), np.nan))[j] = x
    return out, {"joints_from_model_points": int((source == 1).sum()),
                 "joints_from_dlt": int((source == 2).sum()),
                 "joints_not_triangulated": int((source == 0).sum()),
                 "left_right_relabelled": swaps}


# ----------------------------------------------------------------------------- left/right swaps

def mirror_joints() -> np.ndarray:
    """[17] COCO-17 index of each joint's left/right counterpart (itself for the nose)."""
    names = skeleton.COCO17_JOINTS
    swap = {"l_": "r_", "r_": "l_"}
    return np.array([skeleton.JOINT_INDEX.get(swap.get(n[:2], "") + n[2:], i) if n[:2] in swap else i
                     for i, n in enumerate(names)])


def _point_lookup(points: dict[int, np.ndarray]):
    """A function packed keys [N] -> points [N x 3] (NaN for keys not in ``points``)."""
    keys_all = np.fromiter(points, np.int64, len(points))
    order = np.argsort(keys_all)
    keys_sorted = keys_all[order]
    pts = np.stack([points[k] for k in keys_all[order]]) if len(keys_all) else np.zeros((0, 3))

    def lookup(packed):
        idx = np.clip(np.searchsorted(keys_sorted, packed), 0, max(len(keys_sorted) - 1, 0))
        found = (len(keys_sorted) > 0) & (keys_sorted[idx] == packed) if len(keys_sorted) else \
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
    partner_ok[has_mirror] = (e_mirror[pos_c[has_mirror]] <= max_error_px) & \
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
                         poses: dict[str, tuple[np.ndarray, np.ndarray]], points: dict[int, np.ndarray],
                         max_error_px: float) -> tuple[Observations, dict[str, int]]:
    """Relabel joints whose left/right label is swapped in one view (2D detectors do this often).

    points: {packed key: 3D point} triangulated without trusting any single view (the robust DLT).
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
        if cam not in poses or len(keys) == 0:
            out.keys[cam], out.xy[cam], out.score[cam] = keys, xy, score
            continue
        R, t = poses[cam]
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


# ----------------------------------------------------------------------------- clean-up over the sequence

# 1.4826 x MAD estimates the standard deviation of normally distributed lengths
_MAD_TO_SIGMA = 1.4826
# limbs and torso; face bones (a few cm, often guessed on people seen from behind) are left out
BODY_BONES = tuple(b for b in skeleton.COCO17_BONES if not set(b) & set(skeleton.FACE_JOINTS))


def person_tracks(skeletons: dict[int, dict[int, np.ndarray]]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{person id: (frames [F] ascending, joints [F x 17 x 3])} (copies)."""
    out = {}
    for pid in sorted({p for people in skeletons.values() for p in people}):
        frames = np.array(sorted(f for f, people in skeletons.items() if pid in people), dtype=int)
        out[pid] = frames, np.stack([np.asarray(skeletons[f][pid], float) for f in frames])
    return out


def _write_back(skeletons, pid, frames, J) -> None:
    for i, f in enumerate(frames):
        skeletons[int(f)][pid] = J[i]


def bone_outlier_mask(J: np.ndarray, bones=BODY_BONES, max_rel_dev: float = 0.3,
                      max_sigma: float = 3.0, min_samples: int = 10) -> np.ndarray:
    """[F x J] True where a joint is blamed for bones far from the person's median length.

    J: [F x J x 3] one person's joints over the sequence. A bone is bad in a frame when its length
    differs from its median over the frames by more than ``max_rel_dev`` of the median AND by more
    than ``max_sigma`` robust standard deviations (1.4826 MAD; a bone whose own spread is large
    is not judged by the fixed fraction alone). Bones measured in fewer than ``min_samples`` frames are
    not tested. In each frame the bad bones are explained greedily by the joints with the largest
    share of bad bones among their measured bones, then the most bad bones (a leaf joint with its
    only bone bad, an elbow with both arm bones bad); tied joints are all blamed, since a bone alone cannot say which end
    moved.
    """
    J = np.asarray(J, float)
    bones = np.asarray(bones, int).reshape(-1, 2)
    n_frames, n_joints = J.shape[:2]
    length = np.linalg.norm(J[:, bones[:, 0]] - J[:, bones[:, 1]], axis=-1)   # [F x B], NaN if missing
    measured = np.isfinite(length)
    bad = np.zeros_like(measured)
    for b in range(len(bones)):
        x = length[measured[:, b], b]
        if len(x) < min_samples:
            continue
        med = np.median(x)
        sigma = _MAD_TO_SIGMA * np.median(np.abs(x - med))
        with np.errstate(invalid="ignore"):
            bad[:, b] = measured[:, b] & (np.abs(length[:, b] - med) > max(max_rel_dev * med, max_sigma * sigma))
    blamed = np.zeros((n_frames, n_joints), bool)
    incidence = np.zeros((len(bones), n_joints))
    incidence[np.arange(len(bones)), bones[:, 0]] = 1
    incidence[np.arange(len(bones)), bones[:, 1]] = 1
    for f in np.flatnonzero(bad.any(1)):
        live_bad, live = bad[f].copy(), measured[f].copy()
        while live_bad.any():
            n_bad = live_bad @ incidence
            share = n_bad / np.maximum(live @ incidence, 1)
            # most-suspect joint: largest share of bad bones, then most bad bones (an elbow with
            # both arm bones bad explains them, not its wrist whose only bone is one of them)
            rank = np.where(n_bad > 0, share * 100 + n_bad, 0)
            worst = np.flatnonzero(rank == rank.max())
            blamed[f, worst] = True
            gone = incidence[:, worst].any(1)
            live_bad &= ~gone
            live &= ~gone
    return blamed


def reject_bone_outliers(skeletons: dict[int, dict[int, np.ndarray]], max_rel_dev: float = 0.3,
                         bones=BODY_BONES, min_samples: int = 10) -> int:
    """Set to NaN (in place) the joints ``bone_outlier_mask`` blames; returns how many."""
    if max_rel_dev is None or max_rel_dev <= 0:
        return 0
    removed = 0
    for pid, (frames, J) in person_tracks(skeletons).items():
        mask = bone_outlier_mask(J, bones, max_rel_dev, min_samples=min_samples)
        if mask.any():
            J[mask] = np.nan
            removed += int(mask.sum())
            _write_back(skeletons, pid, frames, J)
    return removed


def bone_length_cv(skeletons: dict[int, dict[int, np.ndarray]], bones=BODY_BONES, min_samples: int = 5
                   ) -> float | None:
    """Median over people and bones of the coefficient of variation of the bone's length over
    frames (None when no bone has ``min_samples`` lengths, e.g. a single instant).

    Real people are rigid: 0.016 (synthetic), 0.054 (pose2sim), 0.048 (Shelf). A two-view
    reconstruction of people who are not the same in both views is not: 0.086-1.78 on 8
    synthetic pairs of cameras from different scenes (tools/eval_pair_support.py).
    """
    cvs = []
    for _, J in person_tracks(skeletons).values():
        for a, b in bones:
            lengths = np.linalg.norm(J[:, a] - J[:, b], axis=-1)
            lengths = lengths[np.isfinite(lengths)]
            if len(lengths) >= min_samples and lengths.mean() > 0:
                cvs.append(lengths.std() / lengths.mean())
    return float(np.median(cvs)) if cvs else None


def _running_median(frames: np.ndarray, X: np.ndarray, half: int) -> np.ndarray:
    """Centred running median of the rows of X [F x D] at ``frames`` (ascending, all rows finite)."""
    out = X.copy()
    for i, f in enumerate(frames):
        before = i - np.searchsorted(frames, f - half)
        after = np.searchsorted(frames, f + half, side="right") - 1 - i
        h = min(before, after)  # as many samples after as before: a ramp stays exact at ends and gaps
        if h > 0:
            out[i] = np.median(X[i - h:i + h + 1], axis=0)
    return out


def median_filter(skeletons: dict[int, dict[int, np.ndarray]], window_frames: int) -> int:
    """Centred running median of every joint over ``window_frames`` frames (odd; in place).

    Frames are frame numbers, not list positions: for each joint, the window holds its samples
    within +-window_frames // 2 frame numbers, as many after as before (fewer at the ends of a
    track and next to missing samples, so that the filter does not drag the motion); a running
    median passes constant-velocity motion unchanged and removes jumps shorter than half the
    window. Missing joints stay missing. Returns the number of joints changed.
    """
    half = int(window_frames) // 2
    if half <= 0:
        return 0
    changed = 0
    for pid, (frames, J) in person_tracks(skeletons).items():
        out = J.copy()
        for j in range(J.shape[1]):
            ok = np.isfinite(J[:, j]).all(1)
            if ok.sum() >= 3:
                out[ok, j] = _running_median(frames[ok], J[ok, j], half)
        changed += int((np.abs(out - J) > 0).any(-1).sum())
        _write_back(skeletons, pid, frames, out)
    return changed


def interpolate_gaps(skeletons: dict[int, dict[int, np.ndarray]], max_gap_frames: int) -> int:
    """Fill joints missing for at most ``max_gap_frames`` consecutive frames of a person by linear
    interpolation between the frames around the gap (in place); returns the number filled."""
    if max_gap_frames <= 0:
        return 0
    filled = 0
    ids = {p for people in skeletons.values() for p in people}
    for pid in ids:
        frames = np.array(sorted(f for f, people in skeletons.items() if pid in people))
        J = np.stack([skeletons[f][pid] for f in frames])  # [F x 17 x 3]
        for j in range(J.shape[1]):
            ok = np.isfinite(J[:, j]).all(1)
            known = np.flatnonzero(ok)
            for a, b in zip(known[:-1], known[1:]):
                if b - a <= 1 or frames[b] - frames[a] - 1 > max_gap_frames:
                    continue
                w = (frames[a + 1:b] - frames[a]) / (frames[b] - frames[a])
                J[a + 1:b, j] = (1 - w)[:, None] * J[a, j] + w[:, None] * J[b, j]
                filled += int(b - a - 1)
        for i, f in enumerate(frames):
            skeletons[f][pid] = J[i]
    return filled
