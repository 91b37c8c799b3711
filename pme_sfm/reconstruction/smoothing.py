"""Per-person clean-up of the triangulated skeletons over the sequence (no I/O).

Skeletons are ``{frame: {person id: [17 x 3]}}`` (COCO-17, NaN = missing), in any units: every
test here is relative (a bone against the person's own median length) or in frames.

- ``reject_bone_outliers``: a person's bones keep their length; a joint that makes its bones far
  longer or shorter than that person's median over the sequence was triangulated from a wrong
  detection (two views agreeing on a wrong wrist, a swapped or drifting joint) and is removed, so
  that ``interpolate_gaps`` refills it from the neighbouring frames.
- ``median_filter``: a centred running median of each joint over a few frames, which removes
  single-frame jumps that survive the bone test without delaying the motion.
"""
from __future__ import annotations

import numpy as np

from pme_sfm import skeleton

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
