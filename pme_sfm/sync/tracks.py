"""Time offsets, part 1: the people's single-view tracklets as signals in time (no I/O).

Tracklets per camera (``matching.tracking.track_camera`` without a length limit): the COCO-17
joints over time, undistorted to normalised image coordinates ([L x J x 2]) and smoothed in time by a
Gaussian (NaN-aware); sampled at fractional frames (linearly, or by the kernel itself), and paired
between two cameras at candidate offsets (``correspondences``). Used by ``pme_sfm.sync.timesync``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pme_sfm.scene import Camera, PoseFrame

logger = logging.getLogger(__name__)


@dataclass
class Tracklet:
    """One person followed in one camera: normalised joints over consecutive frames.

    xy: [L x J x 2] normalised image coordinates (NaN = joint missing), frames start..start+L-1.
    """

    camera: str
    start: int
    xy: np.ndarray
    motion_px: float          # median joint speed in pixels per frame
    num_joints: int           # joints observed
    smooth: np.ndarray | None = None   # xy smoothed in time (``smooth_track``)

    @property
    def length(self) -> int:
        return len(self.xy)


def make_tracklets(camera: Camera, frames: dict[int, PoseFrame], conf: dict) -> list[Tracklet]:
    """Long single-view tracklets of ``camera`` with their normalised body joints."""
    from pme_sfm.matching.tracking import track_camera

    diag = float(np.hypot(camera.width, camera.height))
    tracks = track_camera(frames, camera.name, diag, max_length=None, max_gap_frames=2)
    focal = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    out = []
    for tr in tracks:
        if len(tr) < conf["min_tracklet_frames"]:
            continue
        start, stop = tr.frames[0], tr.frames[-1] + 1
        joints = np.asarray(conf["joints"], int)
        xy = np.full((stop - start, len(joints), 2), np.nan)
        px = np.full_like(xy, np.nan)
        for f, d in zip(tr.frames, tr.detections):
            kp = frames[f].keypoints[d][joints]
            seen = kp[:, 2] >= conf["min_score"]
            px[f - start, seen] = kp[seen, :2]
        seen = np.isfinite(px[..., 0])
        if seen.sum() < 8:
            continue
        xy[seen] = camera.undistort_to_normalized(px[seen])
        speed = np.linalg.norm(np.diff(px, axis=0), axis=-1)
        speed = speed[np.isfinite(speed)]
        motion = float(np.median(speed)) if len(speed) else 0.0
        out.append(Tracklet(camera.name, start, xy, motion, int(seen.sum()),
                            smooth_track(xy, conf["smoothing_frames"])))
    moving = [t for t in out if t.motion_px >= conf["min_motion_px"]]
    moving.sort(key=lambda t: -t.num_joints * t.motion_px)
    logger.debug("camera %s: %d tracklets, %d long, %d moving", camera.name, len(tracks), len(out),
                 len(moving))
    return moving[: conf["max_tracklets"]]


def smooth_track(xy: np.ndarray, sigma: float) -> np.ndarray:
    """[L x J x 2] Gaussian-smoothed in time (NaN-aware; NaN where < 70% of the kernel is observed)."""
    reach = max(1, int(np.ceil(3 * sigma)))
    taps = np.arange(-reach, reach + 1)
    k = np.exp(-0.5 * (taps / sigma) ** 2)
    L = len(xy)
    ok = np.isfinite(xy[..., 0])
    num = np.zeros_like(xy)
    wsum = np.zeros(xy.shape[:2])
    vals = np.where(ok[..., None], xy, 0.0)
    for tap, w in zip(taps, k):
        lo, hi = max(0, -tap), min(L, L - tap)
        num[lo:hi] += w * vals[lo + tap:hi + tap]
        wsum[lo:hi] += w * ok[lo + tap:hi + tap]
    out = num / np.maximum(wsum, 1e-12)[..., None]
    out[wsum < 0.7 * k.sum()] = np.nan
    return out


def sample_track(tr: Tracklet, s: np.ndarray) -> np.ndarray:
    """The smoothed tracklet at fractional frames ``s`` [...] (linear between frames) -> [... x J x 2];
    NaN outside the tracklet or where a joint is missing."""
    pos = s - tr.start
    i0 = np.floor(pos).astype(int)
    a = (pos - i0)[..., None, None]
    inside = (i0 >= 0) & (i0 <= tr.length - 1)
    i1 = np.where(a[..., 0, 0] > 1e-9, i0 + 1, i0)
    inside &= i1 <= tr.length - 1
    i0c, i1c = np.clip(i0, 0, tr.length - 1), np.clip(i1, 0, tr.length - 1)
    out = (1 - a) * tr.smooth[i0c] + a * tr.smooth[i1c]
    out[~inside] = np.nan
    return out


def sample_track_kernel(tr: Tracklet, s: np.ndarray, sigma: float) -> np.ndarray:
    """The tracklet at fractional frames ``s`` [...] by the Gaussian kernel evaluated there (the same
    noise reduction at every fractional part, unlike interpolating between frames, whose score would
    peak at the frames themselves) -> [... x J x 2]; NaN where < 70% of the kernel is observed."""
    reach = max(1, int(np.ceil(3 * sigma)))
    taps = np.arange(-reach, reach + 1)
    g = np.rint(s).astype(int)[..., None] + taps
    w = np.exp(-0.5 * ((g - s[..., None]) / sigma) ** 2)
    idx = g - tr.start
    inside = (idx >= 0) & (idx < tr.length)
    vals = tr.xy[np.clip(idx, 0, tr.length - 1)]
    ok = inside[..., None] & np.isfinite(vals[..., 0])
    wj = w[..., None] * ok
    wsum = wj.sum(-2)
    out = np.einsum("...tj,...tjc->...jc", wj, np.where(ok[..., None], vals, 0.0))
    out = out / np.maximum(wsum, 1e-12)[..., None]
    out[wsum < 0.7 * w.sum(-1)[..., None]] = np.nan
    return out


def correspondences(a: Tracklet, b: Tracklet, fps_a: float, fps_b: float, offsets_b_frames: np.ndarray,
                     conf: dict, step: int = 1, kernel: bool = False):
    """Joint pairs of tracklets a and b for each offset of B relative to A (in B's frames):
    (xa, xb [D' x M x 2], the offsets used [D'] mask) or None when they never overlap enough."""
    fa = np.arange(a.start, a.start + a.length, step, dtype=float)
    sb = fa[None, :] * (fps_b / fps_a) - offsets_b_frames[:, None]      # [D x N]
    overlap = ((sb >= b.start) & (sb <= b.start + b.length - 1)).sum(1) * step
    use = overlap >= conf["min_overlap_frames"]
    if not use.any():
        return None
    # the same kernel on both sides: a sampled at its own frames, b at the matching instants
    if kernel:
        xa = sample_track_kernel(a, fa, conf["smoothing_frames"])
        xb = sample_track_kernel(b, sb[use], conf["smoothing_frames"])
    else:
        xa = sample_track(a, fa)                                         # [N x J x 2]
        xb = sample_track(b, sb[use])                                    # [D' x N x J x 2]
    D = int(use.sum())
    xa_d = np.broadcast_to(xa.reshape(1, -1, 2), (D, xa.shape[0] * xa.shape[1], 2))
    return xa_d, xb.reshape(D, -1, 2), use
