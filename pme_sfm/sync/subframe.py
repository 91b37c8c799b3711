"""Time offsets, part 4: sub-frame offsets (no I/O).

Per usable camera pair, the profile over a 0.1-frame grid of the best 5-dof essential matrix (scipy
least squares on Cauchy-robust Sampson distances, the same joints at every trial offset: sums over
more joints would favour some offsets, and an 8-dof fit would absorb part of the shift), with the
tracks interpolated in time by their Gaussian kernel; a parabola at its peak. The same robust least
squares over the camera graph as for the integers gives the continuous offsets (the integer may
move by one). Used by ``pme_sfm.sync.timesync``.
"""
from __future__ import annotations

import numpy as np

from pme_sfm.sync.epipolar import explained_pairs, fit_essential, refine_essential_rt
from pme_sfm.sync.graph import PairEvidence, pair_weight, solve_offsets
from pme_sfm.sync.tracks import Tracklet, correspondences


def refine_subframe(selected, fps_a: float, fps_b: float, k0: float, tau: float, conf: dict) -> float:
    """Sub-frame offset of B relative to A near the integer ``k0``: the profile over a 0.1-frame grid
    (+-1.2 frames) of the best 5-dof essential matrix (``refine_essential_rt``, on the same joints at
    every trial offset), and a parabola fitted over +-0.5 frame of its peak. NaN without a clear peak."""
    tau = tau * conf["subframe_threshold_factor"]
    grid = k0 + np.arange(-12, 13) / 10.0
    xs_a, xs_b = [], []
    for a, b in selected:
        c = correspondences(a, b, fps_a, fps_b, grid, conf, kernel=True)
        if c is None or not c[2].all():
            continue
        # the same joints at every trial offset: a sum over more joints would favour some offsets
        common = (np.isfinite(c[0]).all(-1) & np.isfinite(c[1]).all(-1)).all(0)
        xs_a.append(c[0][:, common])
        xs_b.append(c[1][:, common])
    if not xs_a or sum(x.shape[1] for x in xs_a) < 16:
        return float("nan")
    XA, XB = np.concatenate(xs_a, 1), np.concatenate(xs_b, 1)
    E0, _ = fit_essential(XA[len(grid) // 2][None], XB[len(grid) // 2][None], tau, iterations=4)
    # the profile over offsets of the best 5-dof geometry (an 8-dof linear fit absorbs more of a shift)
    score = -np.array([refine_essential_rt(E0[0], XA[d], XB[d], tau)[1] for d in range(len(grid))])
    i = int(np.argmax(score))
    if not 2 <= i <= len(grid) - 3:
        return float("nan")
    near = slice(max(0, i - 5), i + 6)          # a parabola fitted over +-0.5 frame of the peak
    c2, c1, _ = np.polyfit(grid[near] - grid[i], score[near], 2)
    step = -c1 / (2 * c2) if c2 < 0 else np.inf
    if abs(step) > 0.5:          # no clear peak: this pair gives no sub-frame evidence
        return float("nan")
    return float(grid[i] + step)


def subframe_offsets(names: list[str], reference: str, fps: dict[str, float], usable: list[PairEvidence],
                     tracks: dict[str, list[Tracklet]], integer: dict[str, int], conf: dict
                     ) -> tuple[dict[str, float], dict[str, int]]:
    """(continuous offsets, integer offsets), in each camera's frames, refined from ``integer``;
    sets each pair's ``subframe``."""
    continuous = {n: float(integer[n]) for n in names}
    integer = dict(integer)
    fine = []
    for p in usable:
        k0 = integer[p.camera_b] - integer[p.camera_a] * fps[p.camera_b] / fps[p.camera_a]
        ta, tb, fa, fb = tracks[p.camera_a], tracks[p.camera_b], fps[p.camera_a], fps[p.camera_b]
        selected = explained_pairs(ta, tb, fa, fb, float(np.round(k0)), p.E, p.tau, conf)
        if not selected:
            continue
        p.subframe = refine_subframe(selected, fa, fb, float(np.round(k0)), p.tau, conf)
        if np.isfinite(p.subframe):
            fine.append((p.camera_a, p.camera_b, p.subframe / fps[p.camera_b], pair_weight(p)))
    sub_s = solve_offsets(names, reference, fps, fine, huber_s=0.5 / max(fps.values()))
    for n in names:
        # the sub-frame solution may move a camera to the neighbouring integer (the integer search
        # scores sums over overlaps that change with the offset); never further
        if np.isfinite(sub_s[n]) and abs(sub_s[n] * fps[n] - integer[n]) <= 1.5:
            continuous[n] = sub_s[n] * fps[n]
            integer[n] = int(round(continuous[n]))
    return continuous, integer
