"""Time offsets, part 5: a camera's poses resampled onto the reference timeline (no I/O)."""
from __future__ import annotations

import numpy as np

from pme_sfm.scene import Camera, PoseFrame


def resample_poses(camera: Camera, frames: dict[int, PoseFrame], offset_frames: float, fps: float,
                   fps_ref: float, ref_frames: range) -> dict[int, PoseFrame]:
    """The camera's poses on the reference timeline: reference frame g shows this camera's
    fractional frame s = (g / fps_ref) * fps - offset_frames. Each person of the nearest frame is
    linearly interpolated with the same person (tracked) in the other neighbouring frame when
    there is one, else kept as it is. Frames with no nearby camera frame are left out."""
    from pme_sfm.matching.tracking import track_camera

    if not frames:
        return {}
    integral = abs(offset_frames - round(offset_frames)) < 1e-6 and abs(fps - fps_ref) < 1e-9
    out: dict[int, PoseFrame] = {}
    if integral:
        k = int(round(offset_frames))
        for g in ref_frames:
            if g - k in frames:
                out[g] = frames[g - k]
        return out
    diag = float(np.hypot(camera.width, camera.height))
    succ: dict[tuple[int, int], int] = {}
    pred: dict[tuple[int, int], int] = {}
    for tr in track_camera(frames, camera.name, diag, max_length=None, max_gap_frames=0):
        for (f0, d0), (f1, d1) in zip(zip(tr.frames, tr.detections), zip(tr.frames[1:], tr.detections[1:])):
            if f1 == f0 + 1:
                succ[(f0, d0)] = d1
                pred[(f1, d1)] = d0
    for g in ref_frames:
        s = g * fps / fps_ref - offset_frames
        n = int(np.floor(s + 0.5))
        if n not in frames:
            continue
        pf = frames[n]
        kps = np.array(pf.keypoints, dtype=float, copy=True)
        alpha = s - n                      # in [-0.5, 0.5)
        other = n + (1 if alpha >= 0 else -1)
        link = succ if alpha >= 0 else pred
        a = abs(alpha)
        if a > 1e-9 and other in frames:
            for d in range(len(kps)):
                e = link.get((n, d))
                if e is None:
                    continue
                ko = frames[other].keypoints[e]
                both = (kps[d, :, 2] > 0) & (ko[:, 2] > 0)
                kps[d, both, :2] = (1 - a) * kps[d, both, :2] + a * ko[both, :2]
                kps[d, both, 2] = np.minimum(kps[d, both, 2], ko[both, 2])
        out[g] = PoseFrame(keypoints=kps, features=pf.features)
    return out
