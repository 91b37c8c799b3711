"""The rigidity of the people's bones as a cue for the focal lengths' common scale (``rigidity_scale``),
and the reprojection cost both cues are weighed against. Used by ``intrinsics``."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from pme_sfm.reconstruction import mapping


def squared_error(rec) -> tuple[float, int]:
    """(sum of squared reprojection errors (px^2, each track's mean error per observation), residuals)."""
    rec.update_point_3d_errors()
    cost, n = 0.0, 0
    for p in rec.points3D.values():
        k = p.track.length()
        cost += float(p.error) ** 2 * k
        n += 2 * k
    return cost, n


def adjusted_at_scale(model_dir: Path, scale: float):
    """The pass-1 model with every focal length times ``scale`` and held there, poses and points
    bundle-adjusted (pycolmap's BA, intrinsics constant)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    for cam in rec.cameras.values():
        params = np.array(cam.params)
        params[list(cam.focal_length_idxs())] *= scale
        cam.params = params
    mapping.bundle_adjust(rec, max_num_iterations=200)
    return rec


def bone_rigidity(rec, keys: dict[str, np.ndarray], min_samples: int = 5) -> float | None:
    """Median over people and body bones of the coefficient of variation of the bone's length over
    frames, from the model's joint points (``keys``: per image name the int [N x 3] (frame, person,
    joint) of each point2D row, as keypoints_index.npz). None when no bone has ``min_samples``."""
    from pme_sfm.reconstruction.skeletons import BODY_BONES

    joints: dict[tuple[int, int], dict[int, np.ndarray]] = {}
    for p in rec.points3D.values():
        el = p.track.elements[0]
        frame, person, joint = (int(v) for v in keys[rec.images[el.image_id].name][el.point2D_idx])
        if person >= 0:
            joints.setdefault((person, frame), {})[joint] = p.xyz
    cvs = []
    for pid in {k[0] for k in joints}:
        frames = [j for (q, _), j in joints.items() if q == pid]
        for a, b in BODY_BONES:
            lengths = [np.linalg.norm(j[a] - j[b]) for j in frames if a in j and b in j]
            if len(lengths) >= min_samples:
                cvs.append(np.std(lengths) / np.mean(lengths))
    return float(np.median(cvs)) if cvs else None


def rigidity_scale(model_dir: Path, keys: dict[str, np.ndarray], scale_range: tuple[float, float],
                   probe_rel: float) -> dict:
    """The common focal scale s (all focals of the pass-1 model times s) whose bundle-adjusted model
    has the most rigid people (``bone_rigidity`` least): a wrong focal length distorts the
    reconstruction in depth, so bones change length as people move; reprojection alone can prefer
    a wrong focal when 2D joints carry view-dependent biases (real detectors do).

    A grid of steps of 0.1 over ``scale_range``, then 0.025 around its best, then the vertex of a
    parabola fitted to rigidity^2 within 0.05 of the best. Also returns the reprojection cost at 1 -+ ``probe_rel`` (the
    common-mode probe: all focals together). Returns {scale, curve: [[s, rigidity, cost]], ...}."""
    curve: dict[float, tuple[float | None, float]] = {}

    def measure(s: float) -> None:
        s = round(float(s), 4)
        if s not in curve:
            rec = adjusted_at_scale(model_dir, s)
            curve[s] = (bone_rigidity(rec, keys), squared_error(rec)[0])

    low, high = scale_range
    for s in [1.0, 1 - probe_rel, 1 + probe_rel, *np.arange(low, high + 1e-9, 0.1)]:
        measure(s)
    out = {"probe_costs": [curve[round(1 - probe_rel, 4)][1], curve[1.0][1], curve[round(1 + probe_rel, 4)][1]]}
    valid = {s: r for s, (r, _) in curve.items() if r is not None}
    if len(valid) < 3:
        return {**out, "scale": 1.0, "curve": [], "reason": "too few bones measured in several frames"}
    best = min(valid, key=valid.get)
    for s in (best - 0.05, best - 0.025, best + 0.025, best + 0.05):
        if low <= s <= high:
            measure(s)
    valid = {s: r for s, (r, _) in curve.items() if r is not None}
    best = min(valid, key=valid.get)
    # near its minimum the variation adds to the noise's in quadrature: rigidity^2 is a parabola in s,
    # fitted (least squares) over +-0.05 of the best scale
    near = np.array([s for s in valid if abs(s - best) <= 0.05 + 1e-9])
    scale = best
    if len(near) >= 3:
        a, b, _ = np.polyfit(near, [valid[s] ** 2 for s in near], 2)
        if a > 0:
            scale = float(np.clip(-b / (2 * a), near.min(), near.max()))
    return {**out, "scale": round(float(scale), 4),
            "curve": [[s, None if r is None else round(r, 5), round(c, 1)] for s, (r, c) in sorted(curve.items())]}
