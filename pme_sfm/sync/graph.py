"""Time offsets, part 3: the pairs' evidence made consistent over the camera graph (no I/O).

Each pair's best offset and confidence enter a robust (Huber) least squares for the per-camera
offsets (``solve_offsets``); then a coordinate ascent on the summed, normalised pair curves (from that
solution and from the direct pairs with the reference) picks each camera's integer offset
(``integer_offsets``). Used by ``pme_sfm.sync.timesync``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PairEvidence:
    """Score against offset for one camera pair (B relative to A), offsets in B's frames."""

    camera_a: str
    camera_b: str
    offsets_b_frames: np.ndarray     # [D] candidate offsets of B relative to A, in B's frames
    score: np.ndarray                # [D] summed score under the pair's best essential matrix
    tracklet_pairs: int
    E: np.ndarray | None = None      # that essential matrix (normalised coordinates, xb^T E xa = 0)
    tau: float = 0.0                 # inlier threshold used (normalised units)
    best: float = float("nan")       # best offset (B frames), integer search
    confidence: float = 0.0
    subframe: float = float("nan")   # refined best offset (B frames)


def pair_weight(p: PairEvidence) -> float:
    """A pair's weight in the least squares: its confidence times the square root of its peak."""
    return p.confidence * np.sqrt(max(float(np.nanmax(p.score)), 0.0))


def peak_confidence(offsets: np.ndarray, score: np.ndarray, exclude: float = 5.0) -> tuple[float, float]:
    """(best offset, confidence): confidence = 1 - (best score more than ``exclude`` away) / peak."""
    if not len(score) or not np.isfinite(score).any() or np.nanmax(score) <= 0:
        return float("nan"), 0.0
    i = int(np.nanargmax(score))
    far = np.abs(offsets - offsets[i]) > exclude
    second = float(np.nanmax(score[far])) if far.any() else 0.0
    base = float(np.nanmedian(score))
    if score[i] - base <= 0:
        return float(offsets[i]), 0.0
    return float(offsets[i]), float(np.clip((score[i] - max(second, base)) / (score[i] - base), 0.0, 1.0))


def solve_offsets(names: list[str], reference: str, fps: dict[str, float],
                  pairs: list[tuple[str, str, float, float]], iterations: int = 10,
                  huber_s: float | None = None) -> dict[str, float]:
    """Robust least squares on the camera graph: offset_s[B] - offset_s[A] = d for each
    (A, B, d seconds, weight); the reference is 0. Cameras not connected to it get NaN."""
    others = [n for n in names if n != reference]
    col = {n: i for i, n in enumerate(others)}
    # connected component of the reference
    reach, grew = {reference}, True
    while grew:
        grew = False
        for a, b, _, w in pairs:
            if w > 0 and (a in reach) != (b in reach):
                reach |= {a, b}
                grew = True
    rows, rhs, wts = [], [], []
    for a, b, d, w in pairs:
        if w <= 0 or a not in reach or b not in reach:
            continue
        r = np.zeros(len(others))
        if b != reference:
            r[col[b]] += 1
        if a != reference:
            r[col[a]] -= 1
        rows.append(r)
        rhs.append(d)
        wts.append(w)
    out = {n: (0.0 if n == reference else float("nan")) for n in names}
    if not rows:
        return out
    A, y, w0 = np.array(rows), np.array(rhs), np.array(wts, float)
    known = [col[n] for n in others if n in reach]
    A = A[:, known]
    if huber_s is None:
        huber_s = 1.0 / max(fps.values())
    w = w0.copy()
    for _ in range(iterations):
        sw = np.sqrt(w)
        x, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
        res = np.abs(A @ x - y)
        w = w0 * np.where(res <= huber_s, 1.0, huber_s / np.maximum(res, 1e-12))
    for k, i in enumerate(known):
        out[others[i]] = float(x[k])
    return out


def camera_curve(camera: str, offsets_s: dict[str, float], fps: dict[str, float],
                 pairs: list[PairEvidence], grid_frames: np.ndarray) -> np.ndarray:
    """Summed evidence [G] for ``camera``'s offset on ``grid_frames`` (its own frames), with every
    other camera at its current offset."""
    total = np.zeros(len(grid_frames))
    grid_s = grid_frames / fps[camera]
    for p in pairs:
        if camera not in (p.camera_a, p.camera_b) or p.confidence <= 0:
            continue
        other = p.camera_b if p.camera_a == camera else p.camera_a
        if not np.isfinite(offsets_s.get(other, np.nan)):
            continue
        d_s = p.offsets_b_frames / fps[p.camera_b]       # offset_s[B] - offset_s[A]
        if p.camera_b == camera:   # offset_s[camera] = offset_s[other] + d
            x = offsets_s[other] + d_s
        else:                      # offset_s[camera] = offset_s[other] - d
            x = offsets_s[other] - d_s
        order = np.argsort(x)
        total += np.interp(grid_s, x[order], normalised(p.score)[order], left=0.0, right=0.0)
    return total


def normalised(score: np.ndarray) -> np.ndarray:
    """A pair curve scaled so its median is 0 and its peak 1 (every pair votes alike)."""
    base = float(np.median(score))
    top = float(score.max())
    return np.clip((score - base) / max(top - base, 1e-12), 0.0, None)


def objective(offsets_s: dict[str, float], fps: dict[str, float], pairs: list[PairEvidence]) -> float:
    total = 0.0
    for p in pairs:
        d = (offsets_s[p.camera_b] - offsets_s[p.camera_a]) * fps[p.camera_b]
        if np.isfinite(d):
            total += p.confidence * float(np.interp(d, p.offsets_b_frames, normalised(p.score), 0.0, 0.0))
    return total


def _starts(names: list[str], reference: str, fps: dict[str, float], usable: list[PairEvidence]) -> list[dict]:
    """Starting offsets (s): the least-squares solution, and each camera straight from its pair with
    the reference."""
    inits = [solve_offsets(names, reference, fps,
                           [(p.camera_a, p.camera_b, p.best / fps[p.camera_b], pair_weight(p)) for p in usable])]
    direct = {n: 0.0 for n in names}
    for p in usable:   # each camera straight from its pair with the reference
        if p.camera_a == reference:
            direct[p.camera_b] = p.best / fps[p.camera_b]
        elif p.camera_b == reference:
            direct[p.camera_a] = -p.best / fps[p.camera_b]
    inits.append({n: (direct[n] if np.isfinite(inits[0][n]) else np.nan) for n in names})
    return inits


def integer_offsets(names: list[str], reference: str, fps: dict[str, float], usable: list[PairEvidence],
                    grids: dict[str, np.ndarray]) -> tuple[dict[str, float], dict]:
    """(offsets in s, per camera (grid, summed curve)): a coordinate ascent on the summed
    (normalised) pair curves from each start of ``_starts``; the best end wins."""
    best_J, offsets_s, evidence = -1.0, None, {}
    for start in _starts(names, reference, fps, usable):
        cur, ev = dict(start), {}
        for _ in range(3):
            for n in names:
                if n == reference or not np.isfinite(cur[n]):
                    continue
                curve = camera_curve(n, cur, fps, usable, grids[n])
                if curve.max() > 0:
                    cur[n] = float(grids[n][int(np.argmax(curve))]) / fps[n]
                ev[n] = (grids[n], curve)
        J = objective(cur, fps, usable)
        if offsets_s is None or J > best_J:
            best_J, offsets_s, evidence = J, cur, ev
    return offsets_s, evidence
