"""The 3D people of a reconstruction, from the posed cameras (no I/O): triangulation, left/right
repair, and per-person clean-up over the sequence.

Skeletons are ``{frame: {person id: [17 x 3]}}`` (COCO-17, NaN = missing). The order of work
(``reconstruct`` calls it in this order):

- ``triangulate_skeletons``: robust DLT of every joint (``triangulation.triangulate_keys``) from the adjusted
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

from dataclasses import dataclass

import numpy as np

from pme_sfm import skeleton
from pme_sfm.errors import ReconstructionError
from pme_sfm.reconstruction import mapping
from pme_sfm.reconstruction.correspondences import Observations, build_observations, min_score_per_joint, unpack_keys
from pme_sfm.reconstruction.left_right import fix_left_right_swaps
from pme_sfm.reconstruction.triangulation import retriangulate_changed, triangulate_keys
from pme_sfm.scene import Camera, Scene

# ----------------------------------------------------------------------------- triangulation

def skeletons_from_points(allk: np.ndarray, X: np.ndarray) -> dict[int, dict[int, np.ndarray]]:
    """Packed keys [N] (sorted) and their points [N x 3] -> {frame: {id: [17 x 3]}} (NaN = missing)."""
    keys = unpack_keys(allk)
    starts = np.r_[True, (np.diff(keys[:, 0]) != 0) | (np.diff(keys[:, 1]) != 0)] if len(keys) else np.zeros(0, bool)
    group = np.cumsum(starts) - 1                                   # one (frame, person) per group
    joints = np.full((int(starts.sum()), skeleton.NUM_JOINTS, 3), np.nan)
    joints[group, keys[:, 2]] = X
    out: dict[int, dict[int, np.ndarray]] = {}
    for g, (f, p) in enumerate(keys[starts, :2].tolist()):
        out.setdefault(f, {})[p] = joints[g]
    return out


def triangulate_skeletons(obs: Observations, cameras: dict[str, Camera],
                          cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                          min_angle_deg: float, fix_left_right: bool = True,
                          model_points: dict[int, np.ndarray] | None = None) -> tuple[dict, dict]:
    """{frame: {id: [17 x 3]}} in the poses' frame: robust DLT of every joint from the adjusted poses
    (after relabelling left/right swaps with ``fix_left_right``); ``model_points`` ({packed key:
    xyz}, e.g. COLMAP's points) replace the DLT where given. Returns (skeletons, counts)."""
    allk, X, _, _ = triangulate_keys(obs, cameras, cam_from_world, max_error_px, min_angle_deg)
    swaps: dict[str, int] = {}
    if fix_left_right:
        ok = np.isfinite(X).all(1)
        fixed, swaps = fix_left_right_swaps(obs, cameras, cam_from_world, (allk[ok], X[ok]), max_error_px)
        if sum(swaps.values()):
            allk, X = retriangulate_changed(obs, fixed, allk, X, cameras, cam_from_world, max_error_px, min_angle_deg)
    source = np.where(np.isfinite(X).all(1), 2, 0)  # 2 = DLT
    if model_points:
        mk = np.fromiter(model_points, np.int64)
        idx = np.searchsorted(allk, mk)
        inside = (idx < len(allk)) & (allk[np.minimum(idx, len(allk) - 1)] == mk)
        pts = np.stack([model_points[k] for k in mk])
        X[idx[inside]] = pts[inside]
        source[idx[inside]] = 1  # 1 = model point
    found = source > 0
    return skeletons_from_points(allk[found], X[found]), {
        "joints_from_model_points": int((source == 1).sum()), "joints_from_dlt": int((source == 2).sum()),
        "joints_not_triangulated": int((source == 0).sum()), "left_right_relabelled": swaps}


# ----------------------------------------------------------------------------- clean-up over the sequence

# 1.4826 x MAD estimates the standard deviation of normally distributed lengths
_MAD_TO_SIGMA = 1.4826
# limbs and torso; face bones (a few cm, often guessed on people seen from behind) are left out
BODY_BONES = tuple(b for b in skeleton.COCO17_BONES if not set(b) & set(skeleton.FACE_JOINTS))


def person_tracks(skeletons: dict[int, dict[int, np.ndarray]]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{person id: (frames [F] ascending, joints [F x 17 x 3])} (copies), people by ascending id."""
    seen: dict[int, list] = {}
    for f, people in skeletons.items():
        for pid, joints in people.items():
            seen.setdefault(pid, []).append((f, joints))
    out = {}
    for pid in sorted(seen):
        entries = sorted(seen[pid], key=lambda e: e[0])
        out[pid] = (np.array([f for f, _ in entries], dtype=int),
                    np.stack([np.asarray(j, float) for _, j in entries]))
    return out


def _write_back(skeletons, pid, frames, J) -> None:
    for i, f in enumerate(frames.tolist()):
        skeletons[f][pid] = J[i]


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


def running_median(frames: np.ndarray, X: np.ndarray, half: int) -> np.ndarray:
    """Centred running median of the rows of X [F x D] at ``frames`` (ascending, all rows finite)."""
    i = np.arange(len(frames))
    before = i - np.searchsorted(frames, frames - half)
    after = np.searchsorted(frames, frames + half, side="right") - 1 - i
    h = np.minimum(before, after)  # as many samples after as before: a ramp stays exact at ends and gaps
    out = X.copy()
    for width in range(1, int(h.max(initial=0)) + 1):
        at = np.flatnonzero(h == width)
        out[at] = np.median(X[at[:, None] + np.arange(-width, width + 1)], axis=1)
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
                out[ok, j] = running_median(frames[ok], J[ok, j], half)
        changed += int((np.abs(out - J) > 0).any(-1).sum())
        _write_back(skeletons, pid, frames, out)
    return changed


def interpolate_gaps(skeletons: dict[int, dict[int, np.ndarray]], max_gap_frames: int) -> int:
    """Fill joints missing for at most ``max_gap_frames`` consecutive frames of a person by linear
    interpolation between the frames around the gap (in place); returns the number filled."""
    if max_gap_frames <= 0:
        return 0
    filled = 0
    for pid, (frames, J) in person_tracks(skeletons).items():
        for j in range(J.shape[1]):
            known = np.flatnonzero(np.isfinite(J[:, j]).all(1))
            a, b = known[:-1], known[1:]
            gap = (b - a > 1) & (frames[b] - frames[a] - 1 <= max_gap_frames)
            a, b = a[gap], b[gap]
            if len(a) == 0:
                continue
            lengths = b - a - 1
            at = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)  # 0.. per gap
            a, b = np.repeat(a, lengths), np.repeat(b, lengths)
            at += a + 1
            w = (frames[at] - frames[a]) / (frames[b] - frames[a])
            J[at, j] = (1 - w)[:, None] * J[a, j] + w[:, None] * J[b, j]
            filled += int(lengths.sum())
        _write_back(skeletons, pid, frames, J)
    return filled


# ----------------------------------------------------------------------------- step 6 of reconstruct

@dataclass
class People:
    """Step 6: the 3D people in the model frame."""

    skeletons: dict[int, dict[int, np.ndarray]]     # {frame: {person id: [17 x 3]}, NaN = missing}
    stats: dict                                     # report.json "skeletons" (without num_frames)


def triangulate_people(scene: Scene, identities, model, db, cam_from_world, conf: dict, chunk_frames: int = 2000) -> People:
    """Every joint down to ``skeleton_min_score``, in every frame, triangulated from the adjusted poses
    (``triangulate_skeletons``: DLT, left/right repair, the model's points where it has them).

    ``chunk_frames`` frames at a time: every step works per frame (a key's point, a person's left/right
    labels), so the result is the same, while the memory is that of a chunk, not of the recording; the
    chunks in ``conf["processes"]`` forked processes (``processes.process_map``), each process's chunks
    ``chunk_frames`` / processes long, so that the chunks in work at once hold about as much as one did."""
    from pme_sfm.processes import num_processes, process_map

    min_score = np.minimum(min_score_per_joint(conf["min_score"]), conf["skeleton_min_score"])
    model_points = (mapping.model_joint_points(model, db.image_keys, conf["min_track_length"])
                    if conf["skeleton_source"] == "model" else None)
    processes = num_processes(conf.get("processes", 1))
    frames = scene.frames
    if processes > 1 and len(frames) > chunk_frames:
        chunk_frames = max(chunk_frames // processes, 1)
    bounds = frames[::chunk_frames] + [frames[-1] + 1] if frames else [0, 1]

    def triangulate_chunk(frame_range: tuple[int, int]) -> tuple[dict, dict]:
        obs = build_observations(scene, identities, joints=range(skeleton.NUM_JOINTS), min_score=min_score,
                                 frame_range=frame_range, warn=False)  # find_correspondences has warned
        return triangulate_skeletons(obs, scene.cameras, cam_from_world,
                                     conf["triangulation_max_error"] * float(conf["joint_noise_px"]),
                                     conf["min_tri_angle_deg"], conf["fix_left_right"], model_points)

    skeletons, stats = {}, {}
    chunks = list(zip(bounds[:-1], bounds[1:]))
    for part, counts in process_map(triangulate_chunk, chunks, processes,
                                    chunks_per_process=len(chunks)):  # one chunk of frames each
        skeletons.update(part)
        for key, value in counts.items():
            if isinstance(value, dict):
                stats[key] = {c: stats.get(key, {}).get(c, 0) + n for c, n in value.items()}
            else:
                stats[key] = stats.get(key, 0) + value
    return People(skeletons, stats)


def clean_people(people: People, cam_from_world, conf: dict) -> People:
    """The people cleaned over the sequence (in place: bone outliers, gaps, running median); people
    whose bones are not rigid refuse the model."""
    skeletons, stats = people.skeletons, people.stats
    stats["joints_bone_outliers"] = reject_bone_outliers(skeletons, conf["bone_outlier_rel"])
    stats["joints_interpolated"] = interpolate_gaps(skeletons, conf["max_gap_frames"])
    stats["joints_median_filtered"] = median_filter(skeletons, conf["median_filter_frames"])
    stats["bone_length_cv"] = cv = bone_length_cv(skeletons)
    limit = conf["max_bone_length_cv"]
    if cv is not None and limit is not None and cv > limit and not conf["fixed_cam_from_world"]:
        raise ReconstructionError(
            f"the reconstructed people are not rigid: their bones change length by {100 * cv:.0f}% over time "
            f"(median; real people {100 * 0.05:.0f}% or less, max_bone_length_cv {limit}): the "
            f"cameras {sorted(cam_from_world)} probably do not see the same people, or the matching failed")
    return people
