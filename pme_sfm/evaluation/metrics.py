"""Evaluation metrics: cross-view matching (clustering), 3D poses (MPJPE, Campus/Shelf PCP), cameras.

No file I/O. Units: 3D inputs are in the caller's units (metres for the package's GT), errors are
returned in the same units; angles in degrees; percentages in 0..100.

Matching follows the PME paper (Tables 1/3/4, after Palacio et al.): every detection (pose entry
of one camera at one frame) is a sample; only pairs of samples *of the same frame* are scored.
"""
from __future__ import annotations

import logging
from typing import Iterable

import numpy as np

# camera errors live in camera_metrics.py; offered here too, next to every other metric
from pme_sfm.evaluation.camera_metrics import camera_errors, rotation_error_deg  # noqa: F401
from pme_sfm.skeleton import JOINT_INDEX, LAYOUTS

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- matching

def _pair_counts(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Pair-counting statistics of one frame's labels (validated, 1-D)."""
    pred = np.asarray(pred)
    truth = np.asarray(truth)
    if pred.ndim != 1 or pred.shape != truth.shape:
        raise ValueError(f"{pred.shape=} and {truth.shape=} but expected two (N,) label arrays.")
    for name, labels in (("pred", pred), ("truth", truth)):
        if labels.size and not (np.issubdtype(labels.dtype, np.integer)
                                or np.all(np.asarray(labels, float) == np.round(np.asarray(labels, float)))):
            raise ValueError(f"{name} labels must be integers, got dtype {labels.dtype}.")
    pred = pred.astype(np.int64)
    truth = truth.astype(np.int64)
    keep = truth >= 0
    pred, truth = pred[keep], truth[keep]
    n = len(pred)
    if n == 0:
        return dict(n=0, pairs=0, same_both=0, same_pred=0, same_truth=0, purity_hits=0)
    # Unmatched samples (pred < 0) are singletons: give each its own label below all real ones.
    unmatched = pred < 0
    pred = pred.copy()
    pred[unmatched] = pred[~unmatched].max(initial=0) + 1 + np.arange(unmatched.sum())
    _, pred_idx = np.unique(pred, return_inverse=True)
    _, truth_idx = np.unique(truth, return_inverse=True)
    table = np.zeros((pred_idx.max() + 1, truth_idx.max() + 1), dtype=np.int64)
    np.add.at(table, (pred_idx, truth_idx), 1)

    def comb2(x):
        return int((x * (x - 1) // 2).sum())

    return dict(n=n, pairs=n * (n - 1) // 2, same_both=comb2(table),
                same_pred=comb2(table.sum(axis=1)), same_truth=comb2(table.sum(axis=0)),
                purity_hits=int(table.max(axis=1).sum()))


def _scores_from_counts(c: dict) -> dict:
    n, M = c["n"], c["pairs"]
    TP, P, T = c["same_both"], c["same_pred"], c["same_truth"]
    if n == 0:
        nan = float("nan")
        return dict(purity=nan, rand_index=nan, adjusted_rand_index=nan, f_score=nan, num_samples=0)
    purity = c["purity_hits"] / n
    if M == 0:  # a lone sample: trivially right (as scikit-learn's rand_score)
        return dict(purity=purity, rand_index=1.0, adjusted_rand_index=1.0, f_score=1.0, num_samples=n)
    rand_index = (M + 2 * TP - P - T) / M  # (agreeing same-pairs + agreeing different-pairs) / pairs
    expected = P * T / M
    denom = 0.5 * (P + T) - expected
    # denom == 0 only when both labelings are all-singletons or both all-one-cluster: identical.
    ari = 1.0 if denom == 0 else (TP - expected) / denom
    f_score = 1.0 if P + T == 0 else 2 * TP / (P + T)
    return dict(purity=purity, rand_index=rand_index, adjusted_rand_index=float(ari),
                f_score=f_score, num_samples=n)


def clustering_scores(pred: np.ndarray, truth: np.ndarray) -> dict:
    """Purity, Rand index, adjusted Rand index and pairwise F-score of one frame's matching.

    pred [N] int: predicted cluster (person) per sample; any value < 0 = unmatched, and each
    unmatched sample counts as its own singleton cluster. truth [N] int: GT person per sample;
    values < 0 = not a GT person, such samples are left out entirely.

    - purity = (sum over predicted clusters of its largest GT-person count) / N
    - rand_index = fraction of sample pairs on which both labelings agree (same/different)
    - adjusted_rand_index = Hubert-Arabie ARI (as ``sklearn.metrics.adjusted_rand_score``)
    - f_score = pairwise F1: precision = TP / predicted same-cluster pairs, recall = TP / GT
      same-person pairs, TP = pairs that are same-cluster in both; equals 2 TP / (P + T).
    Degenerate cases follow scikit-learn: a single sample, or two labelings that are both all
    singletons, score 1. No samples -> NaN. Also returns ``num_samples`` (after exclusion).
    """
    return _scores_from_counts(_pair_counts(pred, truth))


def pooled_clustering_scores(frames: Iterable[tuple[np.ndarray, np.ndarray]]) -> dict:
    """Matching scores over many frames, pooling pair counts; only pairs within one frame count.

    frames: iterable of (pred [N_f] int, truth [N_f] int), conventions as ``clustering_scores``.
    Per frame the counts TP (same in both), P (same predicted), T (same GT), M (all pairs) and
    the purity hits are computed; they are summed over frames and the single-frame formulas are
    applied to the sums: RI = (ΣM + 2ΣTP − ΣP − ΣT) / ΣM, ARI = (ΣTP − E) / (½(ΣP + ΣT) − E) with
    E = ΣP·ΣT / ΣM, F = 2ΣTP / (ΣP + ΣT), purity = Σhits / ΣN (pooled over samples). This is
    *not* the score of the concatenated labels (cross-frame pairs are excluded) nor a mean of
    per-frame scores (frames weigh by their pair count). Returns the same keys as
    ``clustering_scores`` plus ``num_frames`` (frames with at least one sample kept).
    """
    total = dict(n=0, pairs=0, same_both=0, same_pred=0, same_truth=0, purity_hits=0)
    num_frames = 0
    for pred, truth in frames:
        c = _pair_counts(pred, truth)
        num_frames += c["n"] > 0
        for key in total:
            total[key] += c[key]
    scores = _scores_from_counts(total)
    scores["num_frames"] = num_frames
    return scores


# ----------------------------------------------------------------------------- 3D poses

def mpjpe(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean per-joint position error: mean |pred - gt| over joints finite in both (NaN = missing).

    pred, gt: [... x J x 3], same shape and units; returns the error in those units, NaN when no
    joint is finite in both. No alignment is done here.
    """
    pred = np.asarray(pred, dtype=float)
    gt = np.asarray(gt, dtype=float)
    if pred.shape != gt.shape or pred.ndim < 2 or pred.shape[-1] != 3:
        raise ValueError(f"{pred.shape=} and {gt.shape=} but expected the same (..., J, 3).")
    err = np.linalg.norm(pred - gt, axis=-1)
    ok = np.isfinite(err)
    return float(err[ok].mean()) if ok.any() else float("nan")


SHELF14_JOINTS = LAYOUTS["SHELF15"][:14]
_SHELF_FROM_COCO = np.array([JOINT_INDEX[name] for name in SHELF14_JOINTS[:12]])
_NOSE, _L_SHO, _R_SHO = JOINT_INDEX["nose"], JOINT_INDEX["l_shoulder"], JOINT_INDEX["r_shoulder"]
_S = {name: i for i, name in enumerate(SHELF14_JOINTS)}
_L_EAR, _R_EAR = JOINT_INDEX["l_ear"], JOINT_INDEX["r_ear"]
HEAD_RULES = ("mvpose", "voxelpose")  # published COCO-17 -> Shelf head rules (see coco17_to_shelf14)


def coco17_to_shelf14(joints: np.ndarray, up_axis: int = 2, head_rule: str = "mvpose") -> np.ndarray:
    """COCO-17 3D joints [... x 17 x 3] -> Shelf/Campus 14 joints [... x 14 x 3] (SHELF15 order, first 14).

    The 12 limb joints (ankles, knees, hips, wrists, elbows, shoulders) are copied. The two head
    joints follow one of two published evaluations:

    - "mvpose" (MVPose, Dong et al. CVPR 2019, zju3dv/mvpose src/m_utils/transformation.py
      ``coco2shelf3D``): with m = shoulder midpoint and d = nose - m, bottom_head (neck) = m + d / 2
      and top_head = m + d * f with f = 0.75 on the two horizontal axes and 1.5 on the vertical one.
    - "voxelpose" (VoxelPose, Tu et al. ECCV 2020, microsoft/voxelpose-pytorch
      lib/dataset/shelf.py ``coco2shelf3D``): 0.75 x the MVPose joints + 0.25 x an ear-based
      estimate, with c = ear midpoint: bottom_head = (m + c) / 2, top_head = 2 c - bottom_head.

    ``up_axis`` (2 = z-up as the Shelf/Campus worlds) is the vertical axis of the MVPose factors,
    so poses must be in a frame whose ``up_axis`` is vertical (e.g. after alignment to the GT).
    A missing (NaN) nose or shoulder (or ear, with "voxelpose") makes the derived head joints NaN.
    """
    joints = np.asarray(joints, dtype=float)
    if joints.ndim < 2 or joints.shape[-2:] != (17, 3):
        raise ValueError(f"{joints.shape=} but expected (..., 17, 3) COCO-17 joints.")
    if up_axis not in (0, 1, 2):
        raise ValueError(f"up_axis must be 0, 1 or 2, got {up_axis!r}.")
    if head_rule not in HEAD_RULES:
        raise ValueError(f"head_rule must be one of {HEAD_RULES}, got {head_rule!r}.")
    out = np.empty(joints.shape[:-2] + (14, 3))
    out[..., :12, :] = joints[..., _SHELF_FROM_COCO, :]
    mid_shoulder = 0.5 * (joints[..., _L_SHO, :] + joints[..., _R_SHO, :])
    to_nose = joints[..., _NOSE, :] - mid_shoulder
    factor = np.full(3, 0.75)
    factor[up_axis] = 1.5
    bottom = mid_shoulder + 0.5 * to_nose
    top = mid_shoulder + factor * to_nose
    if head_rule == "voxelpose":
        mid_ear = 0.5 * (joints[..., _L_EAR, :] + joints[..., _R_EAR, :])
        ear_bottom = 0.5 * (mid_shoulder + mid_ear)
        bottom = 0.75 * bottom + 0.25 * ear_bottom
        top = 0.75 * top + 0.25 * (2.0 * mid_ear - ear_bottom)
    out[..., _S["bottom_head"], :] = bottom
    out[..., _S["top_head"], :] = top
    return out


# Limbs of the Campus/Shelf PCP, in the order of the VoxelPose evaluation; "torso" joins the hip
# midpoint to bottom_head and is handled separately.
PCP_LIMBS: dict[str, tuple[int, int]] = {
    "r_lower_leg": (_S["r_ankle"], _S["r_knee"]),
    "r_upper_leg": (_S["r_knee"], _S["r_hip"]),
    "l_upper_leg": (_S["l_hip"], _S["l_knee"]),
    "l_lower_leg": (_S["l_knee"], _S["l_ankle"]),
    "r_lower_arm": (_S["r_wrist"], _S["r_elbow"]),
    "r_upper_arm": (_S["r_elbow"], _S["r_shoulder"]),
    "l_upper_arm": (_S["l_shoulder"], _S["l_elbow"]),
    "l_lower_arm": (_S["l_elbow"], _S["l_wrist"]),
    "head": (_S["bottom_head"], _S["top_head"]),
}
PCP_LIMB_NAMES = tuple(PCP_LIMBS) + ("torso",)
PCP_LIMB_GROUPS = {
    "head": ("head",), "torso": ("torso",),
    "upper_arms": ("r_upper_arm", "l_upper_arm"), "lower_arms": ("r_lower_arm", "l_lower_arm"),
    "upper_legs": ("r_upper_leg", "l_upper_leg"), "lower_legs": ("r_lower_leg", "l_lower_leg"),
}


def _to_shelf14(joints: np.ndarray, layout: str, what: str, head_rule: str = "mvpose") -> np.ndarray:
    joints = np.asarray(joints, dtype=float)
    expected = {"COCO17": 17, "SHELF14": 14, "SHELF15": 15}
    if layout not in expected:
        raise ValueError(f"{what} layout must be one of {sorted(expected)}, got {layout!r}.")
    if joints.shape[-2:] != (expected[layout], 3):
        raise ValueError(f"{what} {joints.shape=} but layout {layout} expects (..., {expected[layout]}, 3).")
    if layout == "COCO17":
        return coco17_to_shelf14(joints, head_rule=head_rule)
    return joints[..., :14, :]


def _limb_endpoints(joints: np.ndarray) -> np.ndarray:
    """[... x 14 x 3] -> [... x 10 x 2 x 3] endpoints of PCP_LIMB_NAMES."""
    ends = [joints[..., [a, b], :] for a, b in PCP_LIMBS.values()]
    hip_mid = 0.5 * (joints[..., _S["r_hip"], :] + joints[..., _S["l_hip"], :])
    ends.append(np.stack([hip_mid, joints[..., _S["bottom_head"], :]], axis=-2))
    return np.stack(ends, axis=-3)


def _mean_joint_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """pred [P x 14 x 3], gt [14 x 3] -> [P] mean error over joints finite in both (inf if none)."""
    err = np.linalg.norm(pred - gt[None], axis=-1)
    ok = np.isfinite(err)
    total = np.where(ok, err, 0.0).sum(axis=-1)
    count = ok.sum(axis=-1)
    return np.where(count > 0, total / np.maximum(count, 1), np.inf)


def pcp(pred: dict, gt: dict, actors: Iterable[int] = (0, 1, 2), alpha: float = 0.5,
        pred_layout: str = "COCO17", gt_layout: str | None = None,
        recall_threshold: float = 0.5, head_rule: str = "mvpose") -> dict:
    """Percentage of Correct Parts, the standard Campus/Shelf protocol (as MVPose / VoxelPose).

    pred: {frame: {person id: [17 x 3]}} predicted people (COCO-17, or ``pred_layout`` "SHELF14"
    / "SHELF15"), in the GT world frame and units. gt: {frame: {actor: [J x 3]}} with J = 15
    (SHELF15) or 14 (SHELF14), or 17 (COCO17, converted with ``coco17_to_shelf14``); ``gt_layout``
    None = by J. NaN = missing. ``head_rule``: the head of COCO-17 poses (``coco17_to_shelf14``).

    The GT defines the frames. For each actor in ``actors`` present in a frame (a GT entry with a
    finite joint), the predicted person with the smallest mean joint error over the 14 joints
    (finite in both) is taken; several actors may take the same prediction. Each of the 10 limbs
    (``PCP_LIMB_NAMES``: lower/upper legs and arms, head = bottom_head–top_head, torso = hip
    midpoint–bottom_head) is correct when the mean of its two endpoint errors is
    <= alpha * GT limb length. No prediction in the frame, or a missing predicted endpoint ->
    the limb is wrong; a limb with a missing GT endpoint is not counted.

    Returns dict: per_actor {actor: %} (correct limbs / counted limbs over the frames, NaN if the
    actor never appears), average (mean of per_actor over actors that appear), per_limb
    {limb: %} and per_limb_group {head, torso, upper_arms, lower_arms, upper_legs, lower_legs: %}
    pooled over actors, recall (fraction of actor-frames whose matched prediction has mean joint
    error < ``recall_threshold``, GT units; VoxelPose's Recall@500mm with metres), num_frames
    (GT frames with at least one scored actor).
    """
    actors = tuple(actors)
    if not alpha > 0:
        raise ValueError(f"alpha must be > 0, got {alpha!r}.")
    correct = {a: np.zeros(len(PCP_LIMB_NAMES)) for a in actors}
    counted = {a: np.zeros(len(PCP_LIMB_NAMES)) for a in actors}
    matched, scored = 0, 0
    frames_scored = 0
    for frame, people in gt.items():
        preds = [np.asarray(p, dtype=float) for p in (pred.get(frame) or {}).values()]
        pred14 = (_to_shelf14(np.stack(preds), pred_layout, "pred", head_rule) if preds
                  else np.zeros((0, 14, 3)))
        any_scored = False
        for actor in actors:
            g = _gt_actor14(people, actor, frame, gt_layout, head_rule)
            if g is None:
                continue
            has_limb, ok, best_error = _score_limbs(pred14, g, alpha)
            counted[actor] += has_limb
            correct[actor] += ok
            matched += best_error < recall_threshold
            any_scored = True
            scored += 1
        frames_scored += any_scored
    return {**_pcp_summary(correct, counted, actors),
            "recall": float(matched / scored) if scored else float("nan"), "num_frames": frames_scored}


def _gt_actor14(people: dict, actor: int, frame, gt_layout: str | None, head_rule: str) -> np.ndarray | None:
    """One GT actor of a frame as Shelf-14 joints, or None when the actor is absent (no finite joint)."""
    if actor not in people:
        return None
    joints = np.asarray(people[actor], dtype=float)
    layout = gt_layout or {14: "SHELF14", 15: "SHELF15", 17: "COCO17"}.get(joints.shape[0])
    if layout is None:
        raise ValueError(f"gt frame {frame} actor {actor}: {joints.shape=} but expected 14 "
                         "(SHELF14), 15 (SHELF15) or 17 (COCO17) joints; or pass gt_layout.")
    g = _to_shelf14(joints, layout, "gt", head_rule)
    return g if np.isfinite(g).any() else None


def _score_limbs(pred14: np.ndarray, g: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(limbs counted, limbs correct, mean joint error of the closest prediction) of one GT actor."""
    gt_ends = _limb_endpoints(g)                        # [10 x 2 x 3]
    gt_len = np.linalg.norm(gt_ends[:, 0] - gt_ends[:, 1], axis=-1)
    has_limb = np.isfinite(gt_len)
    if len(pred14) == 0:
        return has_limb, np.zeros(len(has_limb), bool), float("inf")
    errors = _mean_joint_error(pred14, g)
    best = int(np.argmin(errors))
    pred_ends = _limb_endpoints(pred14[best])
    end_err = np.linalg.norm(pred_ends - gt_ends, axis=-1).mean(axis=-1)   # [10]
    with np.errstate(invalid="ignore"):
        ok = has_limb & (end_err <= alpha * gt_len)                        # NaN -> False
    return has_limb, ok, float(errors[best])


def _pcp_summary(correct: dict, counted: dict, actors: tuple) -> dict:
    """per_actor, average, per_limb and per_limb_group percentages from the limb counts."""
    def pct(c, n):
        return float(100.0 * c / n) if n > 0 else float("nan")

    per_actor = {a: pct(correct[a].sum(), counted[a].sum()) for a in actors}
    present = [v for v in per_actor.values() if np.isfinite(v)]
    for a, v in per_actor.items():
        if not np.isfinite(v):
            logger.warning("PCP: actor %s never appears in the GT; left out of the average", a)
    all_correct = sum(correct.values()) if actors else np.zeros(len(PCP_LIMB_NAMES))
    all_counted = sum(counted.values()) if actors else np.zeros(len(PCP_LIMB_NAMES))
    index = {name: i for i, name in enumerate(PCP_LIMB_NAMES)}
    per_limb = {name: pct(all_correct[i], all_counted[i]) for name, i in index.items()}
    per_group = {g: pct(sum(all_correct[index[n]] for n in names), sum(all_counted[index[n]] for n in names))
                 for g, names in PCP_LIMB_GROUPS.items()}
    return dict(per_actor=per_actor, average=float(np.mean(present)) if present else float("nan"),
                per_limb=per_limb, per_limb_group=per_group)
