"""Time offsets between unsynchronised static cameras, from the people's own motion (no I/O).

Model: camera c's frame f shows the instant ``t = f / fps_c + offset_s[c]`` of the reference
camera's time axis (the reference camera has offset 0). ``offset_frames[c] = offset_s[c] * fps_c``
is the same offset in the camera's own frames: a camera that started 7 frames after the
reference has offset +7 (its frame 0 is the reference's frame 7).

How the offsets are found:
1. **Tracklets** per camera (``matching.tracking.track_camera`` without a length limit): the
   COCO-17 joints over time, undistorted to normalised image coordinates ([L x 17 x 2]) and
   smoothed in time by a Gaussian (sigma 1 frame, NaN-aware). The longest moving ones are kept.
2. **Pair score against offset** (camera B relative to A, in B's frames; B's track sampled at the
   instants of A's frames, so different frame rates share one time axis). Two ways, by size:
   - *small problems* (few tracklets, short clips; e.g. Pose2Sim's one person walking a line):
     the **profile**: at every offset each tracklet pair's own best essential matrix (OpenCV's
     5-point RANSAC) and its truncated-quadratic (MSAC-like) score; each tracklet pair's curve minus
     its median, summed. Linear fits drift on such near-degenerate motion; RANSAC does not.
   - *larger ones*: **hypotheses, then verification**: every tracklet pair fitted with its own linear
     8-point geometry at coarse offsets gives candidate (offset, tracklet pair)s; from each, the
     tracklet pairs its geometry explains (the same people) are fitted with one shared geometry at
     the offsets around it, moving to the best (a local search); the hypothesis whose shared
     geometry explains the most joints wins, and its score against offset is the pair's evidence.
   The inlier threshold is ``threshold_px`` or twice the measured epipolar noise (real detectors
   err by ~1% of a person's height).
3. **Consistency over the camera graph**: each pair's best offset and confidence (how far the peak
   stands above the best offset more than 5 frames away, relative to the curve's median) enter a
   robust (Huber) least squares for the per-camera offsets; then a coordinate ascent on the summed,
   normalised pair curves (from that solution and from the direct pairs with the reference) picks
   each camera's integer offset.
4. **Sub-frame**: per usable pair, the profile over a 0.1-frame grid of the best 5-dof essential
   matrix (scipy least squares on Cauchy-robust Sampson distances, the same joints at every trial
   offset: sums over more joints would favour some offsets, and an 8-dof fit would absorb part of the
   shift), a parabola at its peak; the same least squares gives the continuous offsets (the integer
   may move by one).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from pme_sfm.geometry import skew
from pme_sfm.options import BOOL, FRACTION, Kind, ListOf, Number, merge_options

from pme_sfm.scene import Camera, PoseFrame

logger = logging.getLogger(__name__)

BODY_JOINTS = np.arange(5, 17)   # COCO-17 shoulders .. ankles: the joints detectors place best

default_conf = {
    "reference_camera": None,    # the camera whose time axis is kept; None = the first in cameras.json
    "max_offset_s": 4.0,         # search offsets within +- this many seconds
    "min_score": 0.3,            # joints scoring below this are not used
    "min_tracklet_frames": 15,   # shorter tracklets carry too little motion
    "max_tracklets": 4,          # per camera, the longest moving tracklets are used
    "min_overlap_frames": 15,    # an offset is scored only where two tracklets overlap this long
    "threshold_px": 4.0,         # epipolar distance of an inlier joint (truncated quadratic score)
    "smoothing_frames": 1.0,     # sigma of the Gaussian interpolation in time
    "joints": list(range(17)),   # COCO-17 joints used (all: detectors place the face well too)
    "min_motion_px": 0.5,        # median joint speed (px / frame) below which a tracklet is still
    "min_confidence": 0.05,      # pair curves whose peak stands out less than this are ignored
    "subframe": True,            # refine the integer offsets to 0.1 frame and below
    "subframe_threshold_factor": 3.0,  # sub-frame fits use a wider inlier band (closer to least squares)
    "profile_budget": 3000,      # offsets x tracklet pairs up to which a pair is scored by the RANSAC
                                 # profile (small problems), else by verified hypotheses (fast)
    "profile_max_points": 400,   # joints per RANSAC of the profile
    "profile_ransac_iters": 100,  # RANSAC iterations per offset (wrong offsets would use them all)
    "adaptive_threshold": False,  # hypotheses: threshold from the strongest hypothesis's noise (off:
                                 # measured worse on the synthetic scenes; the profile measures it anyway)
    "ransac": False,             # also try OpenCV's 5-point RANSAC in the shared-geometry fits
    "seed": 0,                   # RANSAC seed (runs are reproducible)
    "hypothesis_frame_step": 6,  # hypotheses: every this many frames of A
    "hypothesis_iterations": 1,  # hypotheses: reweighted linear fits
    "max_hypotheses": 8,         # per camera pair, candidate geometries verified over all tracklets
}
option_constraints = {
    "reference_camera": (Kind(str), None), "max_offset_s": Number(0, 3600, low_open=True), "min_score": FRACTION,
    "min_tracklet_frames": Number(2, 10**6, integer=True), "max_tracklets": Number(1, 1000, integer=True),
    "min_overlap_frames": Number(2, 10**6, integer=True), "threshold_px": Number(0, 1000, low_open=True),
    "smoothing_frames": Number(0, 100), "joints": ListOf(Number(0, 16, integer=True), min_length=1, max_length=17),
    "min_motion_px": Number(0, 1000), "min_confidence": FRACTION, "subframe": BOOL,
    "subframe_threshold_factor": Number(0, 100, low_open=True), "profile_budget": Number(0, 10**9, integer=True),
    "profile_max_points": Number(8, 10**6, integer=True), "profile_ransac_iters": Number(1, 10**6, integer=True),
    "adaptive_threshold": BOOL, "ransac": BOOL, "seed": Number(0, 2**31 - 1, integer=True),
    "hypothesis_frame_step": Number(1, 10**6, integer=True), "hypothesis_iterations": Number(1, 100, integer=True),
    "max_hypotheses": Number(1, 10**4, integer=True)}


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


@dataclass
class SyncResult:
    reference: str
    fps: dict[str, float]
    offset_frames: dict[str, float]              # continuous (sub-frame) offsets, camera frames
    offset_frames_integer: dict[str, int]
    confidence: dict[str, float]
    evidence: dict[str, tuple[np.ndarray, np.ndarray]]   # camera -> (offsets in its frames, score)
    pairs: list[PairEvidence] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    usable: bool = True

    def offset_s(self, camera: str) -> float:
        return self.offset_frames[camera] / self.fps[camera]


# ----------------------------------------------------------------------------- tracklets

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


# ----------------------------------------------------------------------------- pair scores

def _homogeneous(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[... x 3] (x, y, 1), all zero where not ``valid`` (zero rows add nothing to the fits)."""
    h = np.empty((*valid.shape, 3), dtype=x.dtype)
    np.copyto(h[..., :2], np.where(valid[..., None], x, 0))
    h[..., 2] = valid
    return h


def _sampson2(E: np.ndarray, ha: np.ndarray, hb: np.ndarray) -> np.ndarray:
    """Squared Sampson distances [D x M] of correspondences ha, hb [D x M x 3] to E [D x 3 x 3]."""
    Ea = ha @ np.swapaxes(E, -1, -2)                  # rows: E xa
    Eb = hb @ E                                       # rows: E^T xb
    num = np.einsum("...mi,...mi->...m", hb, Ea) ** 2
    den = Ea[..., 0] ** 2 + Ea[..., 1] ** 2 + Eb[..., 0] ** 2 + Eb[..., 1] ** 2
    return num / np.maximum(den, 1e-30)


def fit_essential(xa: np.ndarray, xb: np.ndarray, tau: float, essential: bool = True,
                  iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate offset the best rigid epipolar geometry of correspondences xa, xb [D x M x 2]
    (normalised, NaN = none): linear 8-point with Cauchy reweighting, projected onto the essential
    manifold. Returns (E [D x 3 x 3], MSAC-like scores [D])."""
    valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    ha, hb = _homogeneous(xa, valid), _homogeneous(xb, valid)
    rows = (hb[..., :, None] * ha[..., None, :]).reshape(*valid.shape, 9)   # xb^T E xa = rows . vec(E)
    w = valid.astype(float)
    for _ in range(iterations):
        M = np.swapaxes(rows * w[..., None], -1, -2) @ rows
        _, vecs = np.linalg.eigh(M)
        E = vecs[..., 0].reshape(-1, 3, 3)
        if essential:
            U, _, Vt = np.linalg.svd(E)
            E = U @ np.diag([1.0, 1.0, 0.0]) @ Vt
        err2 = _sampson2(E.astype(ha.dtype), ha, hb)
        w = valid / (1.0 + err2 / tau ** 2)
    return E, (valid * np.clip(1.0 - err2 / tau ** 2, 0.0, None)).sum(-1)


def refine_essential_rt(E0: np.ndarray, xa: np.ndarray, xb: np.ndarray, tau: float) -> tuple[np.ndarray, float]:
    """E on the 5-dof manifold (rotation + unit translation) minimising Cauchy-robust Sampson
    distances of xa, xb [M x 2] (scipy least squares), starting from E0. Returns (E, robust cost)."""
    import cv2
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    ok = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    ha = np.concatenate([xa[ok], np.ones((ok.sum(), 1))], 1)
    hb = np.concatenate([xb[ok], np.ones((ok.sum(), 1))], 1)
    R1, R2, t = cv2.decomposeEssentialMat(E0)
    t = t.ravel()
    R0 = min((R1, R2), key=lambda R: float(np.sum(_sampson2((skew(t) @ R)[None], ha[None], hb[None]))))
    # t on the sphere: t = cos|v| t0 + sin|v| v/|v| with v in the tangent plane (basis b1, b2)
    b1 = np.cross(t, [1.0, 0, 0] if abs(t[0]) < 0.9 else [0, 1.0, 0])
    b1 /= np.linalg.norm(b1)
    b2 = np.cross(t, b1)

    def make(p):
        R = Rotation.from_rotvec(p[:3]).as_matrix() @ R0
        v = p[3] * b1 + p[4] * b2
        n = np.linalg.norm(v)
        tt = t if n < 1e-12 else np.cos(n) * t + np.sin(n) * v / n
        return skew(tt) @ R

    def residuals(p):
        E = make(p)
        Ea, Eb = ha @ E.T, hb @ E
        num = np.einsum("mi,mi->m", hb, Ea)
        den = np.sqrt(Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Eb[:, 0] ** 2 + Eb[:, 1] ** 2)
        return num / np.maximum(den, 1e-15)

    res = least_squares(residuals, np.zeros(5), loss="cauchy", f_scale=tau, method="trf", max_nfev=50)
    return make(res.x), float(res.cost)


def score_with(E: np.ndarray, xa: np.ndarray, xb: np.ndarray, tau: float) -> np.ndarray:
    """MSAC-like scores [D] of correspondences [D x M x 2] under one fixed E [3 x 3]."""
    valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    err2 = _sampson2(E, _homogeneous(xa, valid), _homogeneous(xb, valid))
    return np.where(valid, np.clip(1.0 - err2 / tau ** 2, 0.0, None), 0.0).sum(-1)


def _correspondences(a: Tracklet, b: Tracklet, fps_a: float, fps_b: float, offsets_b_frames: np.ndarray,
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


def _focal(cam_a: Camera, cam_b: Camera) -> float:
    return 0.25 * (cam_a.K[0, 0] + cam_a.K[1, 1] + cam_b.K[0, 0] + cam_b.K[1, 1])


def pair_evidence(cam_a: Camera, cam_b: Camera, tracks_a: list[Tracklet], tracks_b: list[Tracklet],
                  fps_a: float, fps_b: float, offsets_b_frames: np.ndarray, conf: dict
                  ) -> tuple[np.ndarray, int, np.ndarray | None]:
    """Score against offset [D] of a camera pair, and the essential matrix behind it.

    1. Hypotheses: every tracklet pair fitted with its own geometry at every other candidate
       offset (frames subsampled by 2); the peaks that stand highest above that pair's median
       give candidate essential matrices.
    2. Verification: each candidate E scores every offset over all tracklet pairs with E fixed;
       one rigid camera pair must explain all people at the right offset. The best E's curve is kept.
    """
    tau = conf["threshold_px"] / _focal(cam_a, cam_b)
    coarse = offsets_b_frames[::2]
    hyps = []
    corr = {}
    for ia, a in enumerate(tracks_a):
        for ib, b in enumerate(tracks_b):
            c = _correspondences(a, b, fps_a, fps_b, coarse, conf, step=conf["hypothesis_frame_step"])
            if c is None:
                continue
            xa, xb, use = c
            E, s = fit_essential(xa.astype(np.float32), xb.astype(np.float32), tau,
                                 iterations=conf["hypothesis_iterations"])
            prominence = s - np.median(s)
            for k in np.argsort(-prominence)[:3]:
                hyps.append((float(prominence[k]), float(coarse[use][k]), ia, ib))
            corr[(ia, ib)] = None
    if not hyps:
        return np.zeros(len(offsets_b_frames)), 0, None, float("nan"), tau
    hyps.sort(reverse=True)
    if conf["adaptive_threshold"]:
        tau = _noise_scale(tracks_a, tracks_b, fps_a, fps_b, hyps[0], tau, conf)
    # each hypothesis (a tracklet pair at an offset) gives a geometry; the tracklet pairs it explains
    # are fitted with one shared geometry at the offsets near it, moving to the best (a local search);
    # the hypothesis whose shared geometry explains the most joints wins
    best = (-1.0, None, 0.0, [])
    seen = set()
    cache: dict = {}

    def joint_fit(selected, k):
        key = (tuple((id(a), id(b)) for a, b in selected), k)
        if key not in cache:
            cache[key] = _joint_fit(selected, fps_a, fps_b, k, tau, conf)
        return cache[key]

    for _, off, ia, ib in hyps:
        if len(seen) >= conf["max_hypotheses"]:
            break
        if (off, ia, ib) in seen:
            continue
        seen.add((off, ia, ib))
        c = _correspondences(tracks_a[ia], tracks_b[ib], fps_a, fps_b, np.array([off]), conf)
        if c is None:
            continue
        E = fit_essential(c[0], c[1], tau, iterations=4)[0][0]
        k, score, selected = off, -1.0, []
        for _ in range(4):
            selected = _explained_pairs(tracks_a, tracks_b, fps_a, fps_b, k, E, tau, conf)
            if not selected:
                break
            window = k + np.arange(-3, 4)
            fits = [joint_fit(selected, float(w)) for w in window]
            i = int(np.argmax([f[1] for f in fits]))
            E, score = fits[i]
            if window[i] == k:
                break
            k = float(window[i])
        if score > best[0]:
            best = (score, E, k, selected)
    if best[1] is None:
        return np.zeros(len(offsets_b_frames)), len(corr), None, float("nan"), tau
    # the evidence: the winning geometry's score against offset over the tracklet pairs it explains
    # (the same people; other pairings would add chance alignments of different people)
    E = best[1]
    totals = np.zeros(len(offsets_b_frames))
    for a, b in best[3]:
        c = _correspondences(a, b, fps_a, fps_b, offsets_b_frames, conf, step=2)
        if c is not None:
            totals[c[2]] += score_with(E, c[0], c[1], tau)
    return totals, len(corr), E, float(best[2]), tau


def pair_profile(cam_a: Camera, cam_b: Camera, tracks_a: list[Tracklet], tracks_b: list[Tracklet],
                 fps_a: float, fps_b: float, offsets_b_frames: np.ndarray, conf: dict):
    """Score against offset of a camera pair by the profile: at every offset, every tracklet pair's
    own best geometry (OpenCV 5-point RANSAC, at most ``profile_max_points`` joints) and its score;
    each tracklet pair's curve minus its median, summed. Used when the problem is small (few people,
    short clips: one person walking a line, where the shared-geometry hypotheses of
    ``pair_evidence`` drift). Same returns as ``pair_evidence``."""
    tau0 = conf["threshold_px"] / _focal(cam_a, cam_b)
    total = np.zeros(len(offsets_b_frames))
    n, best_pair = 0, None
    for ia, a in enumerate(tracks_a):
        for ib, b in enumerate(tracks_b):
            c = _correspondences(a, b, fps_a, fps_b, offsets_b_frames, conf)
            if c is None:
                continue
            xa, xb, use = c
            ks = np.flatnonzero(use)

            def sample(d):
                ok = np.flatnonzero(np.isfinite(xa[d]).all(-1) & np.isfinite(xb[d]).all(-1))
                if len(ok) > conf["profile_max_points"]:
                    ok = ok[np.linspace(0, len(ok) - 1, conf["profile_max_points"]).astype(int)]
                return xa[d][ok], xb[d][ok]

            # the joints' noise: the smallest robust epipolar spread over a coarse scan of offsets
            # (the right offset shows the detector's noise, wrong ones more)
            spread = []
            for d in range(0, len(ks), max(1, len(ks) // 12)):
                pa, pb = sample(d)
                E, sc = ransac_essential(pa, pb, 5 * tau0, conf["seed"])
                if sc > 0:
                    e = np.sqrt(_sampson2(E[None], _homogeneous(pa, np.ones(len(pa), bool))[None],
                                          _homogeneous(pb, np.ones(len(pb), bool))[None]))[0]
                    spread.append(1.4826 * np.median(e))
            tau = max(tau0, 2.0 * min(spread)) if spread else tau0
            # coarse (every other offset), then every offset within 3 of the best coarse ones
            curve = np.full(len(offsets_b_frames), np.nan)
            done = np.zeros(len(ks), bool)
            for d in range(0, len(ks), 2):
                pa, pb = sample(d)
                curve[ks[d]] = ransac_essential(pa, pb, tau, conf["seed"], conf["profile_ransac_iters"])[1]
                done[d] = True
            coarse = np.nan_to_num(curve[ks], nan=-np.inf)
            for top in np.argsort(-coarse)[:3]:
                for d in range(max(0, top - 3), min(len(ks), top + 4)):
                    if not done[d]:
                        pa, pb = sample(d)
                        curve[ks[d]] = ransac_essential(pa, pb, tau, conf["seed"],
                                                        conf["profile_ransac_iters"])[1]
                        done[d] = True
            # offsets left out take their neighbours' mean (they are far from the peaks)
            idx = np.flatnonzero(np.isfinite(curve))
            if len(idx):
                miss = ks[~done]
                curve[miss] = np.interp(miss, idx, curve[idx])
            base = np.nanmedian(curve)
            curve = np.clip(np.nan_to_num(curve - base, nan=0.0), 0.0, None)
            if best_pair is None or curve.max() > best_pair[0]:
                best_pair = (curve.max(), ia, ib, tau)
            total += curve
            n += 1
    if best_pair is None or total.max() <= 0:
        return total, n, None, float("nan"), tau0
    k = float(offsets_b_frames[int(np.argmax(total))])
    _, ia, ib, tau = best_pair
    c = _correspondences(tracks_a[ia], tracks_b[ib], fps_a, fps_b, np.array([k]), conf)
    E, _ = ransac_essential(c[0][0], c[1][0], tau, conf["seed"])
    return total, n, E, k, tau


def _noise_scale(tracks_a, tracks_b, fps_a, fps_b, hyp, tau: float, conf: dict) -> float:
    """The inlier threshold of a camera pair: ``threshold_px``, or twice the joints' robust epipolar
    noise when larger (real detectors err by ~1% of a person's height: 12 px on pose2sim's 1920 px
    portraits, 2-3 px on the synthetic scenes), measured on the strongest hypothesis fitted loosely."""
    _, off, ia, ib = hyp
    c = _correspondences(tracks_a[ia], tracks_b[ib], fps_a, fps_b, np.array([off]), conf)
    if c is None:
        return tau
    xa, xb = c[0][0], c[1][0]
    valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    if valid.sum() < 16:
        return tau
    E, _ = fit_essential(xa[valid][None], xb[valid][None], 10 * tau, iterations=5)
    e = np.sqrt(_sampson2(E, _homogeneous(xa[valid], np.ones(valid.sum(), bool))[None],
                          _homogeneous(xb[valid], np.ones(valid.sum(), bool))[None]))[0]
    return float(max(tau, 2.0 * 1.4826 * np.median(e)))


def _sampson_at(tracks_a, tracks_b, fps_a, fps_b, offset: float, E: np.ndarray, conf: dict):
    """For each tracklet pair with common joints at one offset: (a, b, xa, xb, valid, squared
    Sampson errors under E)."""
    for a in tracks_a:
        for b in tracks_b:
            c = _correspondences(a, b, fps_a, fps_b, np.array([offset]), conf)
            if c is None:
                continue
            xa, xb = c[0][0], c[1][0]
            valid = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
            yield a, b, xa, xb, valid, _sampson2(E, _homogeneous(xa, valid), _homogeneous(xb, valid))


def _explained_pairs(tracks_a, tracks_b, fps_a, fps_b, k: float, E: np.ndarray, tau: float, conf: dict):
    """Tracklet pairs of which E explains at least half the joints at offset k (the same people)."""
    out = []
    for a, b, _, _, valid, e2 in _sampson_at(tracks_a, tracks_b, fps_a, fps_b, k, E, conf):
        if valid.sum() >= 16 and (valid & (e2 < 4 * tau ** 2)).sum() >= 0.5 * valid.sum():
            out.append((a, b))
    return out


def refine_subframe(selected, fps_a: float, fps_b: float, k0: float, tau: float, conf: dict) -> float:
    """Sub-frame offset of B relative to A near the integer ``k0``: the profile over a 0.1-frame grid
    (+-1.2 frames) of the best 5-dof essential matrix (``refine_essential_rt``, on the same joints at
    every trial offset), and a parabola fitted over +-0.5 frame of its peak. NaN without a clear peak."""
    tau = tau * conf["subframe_threshold_factor"]
    grid = k0 + np.arange(-12, 13) / 10.0
    xs_a, xs_b = [], []
    for a, b in selected:
        c = _correspondences(a, b, fps_a, fps_b, grid, conf, kernel=True)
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


def _joint_fit(selected, fps_a, fps_b, k: float, tau: float, conf: dict, kernel: bool = False):
    """(E, score) of one geometry fitted to all selected tracklet pairs at offset k."""
    xs_a, xs_b = [], []
    for a, b in selected:
        c = _correspondences(a, b, fps_a, fps_b, np.array([k]), conf, kernel=kernel)
        if c is not None:
            xs_a.append(c[0][0])
            xs_b.append(c[1][0])
    if not xs_a:
        return np.eye(3), -1.0
    xa, xb = np.concatenate(xs_a), np.concatenate(xs_b)
    E, score = fit_essential(xa[None], xb[None], tau, iterations=4)
    E, score = E[0], float(score[0])
    if conf["ransac"]:
        # the 5-point RANSAC copes with the near-degenerate configurations of one person walking a
        # line, where the linear 8-point fit drifts; the better-scoring geometry is kept
        E2, s2 = ransac_essential(xa, xb, tau, conf["seed"])
        if s2 > score:
            E, score = E2, s2
    return E, score


def ransac_essential(xa: np.ndarray, xb: np.ndarray, tau: float, seed: int = 0,
                     max_iters: int = 500) -> tuple[np.ndarray, float]:
    """OpenCV's 5-point RANSAC essential matrix on normalised correspondences [M x 2] (NaN = none);
    returns (E, MSAC-like score), (identity, -1) when it fails."""
    import cv2

    ok = np.isfinite(xa).all(-1) & np.isfinite(xb).all(-1)
    if ok.sum() < 8:
        return np.eye(3), -1.0
    pa, pb = xa[ok].astype(np.float64), xb[ok].astype(np.float64)
    cv2.setRNGSeed(int(seed))
    Es, _ = cv2.findEssentialMat(pa, pb, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=float(tau),
                                 maxIters=int(max_iters))
    if Es is None:
        return np.eye(3), -1.0
    best = (np.eye(3), -1.0)
    for E in Es.reshape(-1, 3, 3):
        sc = float(score_with(E, pa[None], pb[None], tau)[0])
        if sc > best[1]:
            best = (E, sc)
    return best


def refine_essential(cam_a: Camera, cam_b: Camera, tracks_a, tracks_b, fps_a, fps_b, offset_b_frames: float,
                     E: np.ndarray, conf: dict) -> np.ndarray:
    """E refitted at one offset on the joints of all tracklet pairs that E already explains
    (the right person pairs), with Cauchy reweighting."""
    tau = conf["threshold_px"] / _focal(cam_a, cam_b)
    xs_a, xs_b = [], []
    for _, _, xa, xb, valid, e2 in _sampson_at(tracks_a, tracks_b, fps_a, fps_b, offset_b_frames, E, conf):
        if (valid & (e2 < tau ** 2)).sum() >= 0.5 * max(valid.sum(), 1):
            keep = valid & (e2 < 9 * tau ** 2)
            xs_a.append(xa[keep])
            xs_b.append(xb[keep])
    if not xs_a or sum(len(x) for x in xs_a) < 16:
        return E
    E2, _ = fit_essential(np.concatenate(xs_a)[None], np.concatenate(xs_b)[None], tau, iterations=5)
    return E2[0]


def pair_scores_fixed(cam_a: Camera, cam_b: Camera, tracks_a, tracks_b, fps_a, fps_b,
                      offsets_b_frames: np.ndarray, E: np.ndarray, conf: dict) -> np.ndarray:
    """Score against (fractional) offsets of a camera pair under one fixed essential matrix."""
    tau = conf["threshold_px"] / _focal(cam_a, cam_b)
    total = np.zeros(len(offsets_b_frames))
    for a in tracks_a:
        for b in tracks_b:
            c = _correspondences(a, b, fps_a, fps_b, offsets_b_frames, conf)
            if c is not None:
                total[c[2]] += score_with(E, c[0], c[1], tau)
    return total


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


def _parabola_peak(x: np.ndarray, y: np.ndarray) -> float:
    i = int(np.nanargmax(y))
    if 0 < i < len(y) - 1 and np.isfinite(y[i - 1:i + 2]).all():
        y0, y1, y2 = y[i - 1:i + 2]
        den = y0 - 2 * y1 + y2
        if den < 0:
            return float(x[i] + 0.5 * (y0 - y2) / den * (x[1] - x[0]))
    return float(x[i])


# ----------------------------------------------------------------------------- the camera graph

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
        total += np.interp(grid_s, x[order], _normalised(p.score)[order], left=0.0, right=0.0)
    return total


def _normalised(score: np.ndarray) -> np.ndarray:
    """A pair curve scaled so its median is 0 and its peak 1 (every pair votes alike)."""
    base = float(np.median(score))
    top = float(score.max())
    return np.clip((score - base) / max(top - base, 1e-12), 0.0, None)


def _objective(offsets_s: dict[str, float], fps: dict[str, float], pairs: list[PairEvidence]) -> float:
    total = 0.0
    for p in pairs:
        d = (offsets_s[p.camera_b] - offsets_s[p.camera_a]) * fps[p.camera_b]
        if np.isfinite(d):
            total += p.confidence * float(np.interp(d, p.offsets_b_frames, _normalised(p.score), 0.0, 0.0))
    return total


def estimate_offsets(cameras: dict[str, Camera], poses: dict[str, dict[int, PoseFrame]],
                     fps: dict[str, float], config: dict | None = None) -> SyncResult:
    """Each camera's offset to the reference camera from the people's motion (see the module doc)."""
    conf = {**default_conf, **(config or {})}
    names = [n for n in cameras if poses.get(n)]
    reference = conf["reference_camera"] or next(iter(cameras))
    if reference not in cameras:
        from pme_sfm.errors import InputError

        raise InputError(f"sync: reference camera {reference!r} is not among {sorted(cameras)}")
    warnings: list[str] = []
    tracks = {n: make_tracklets(cameras[n], poses[n], conf) for n in names}
    for n in cameras:
        if not tracks.get(n):
            warnings.append(f"camera {n}: no moving person tracked for {conf['min_tracklet_frames']}+ "
                            "frames; its offset cannot be measured")
    grids = {n: np.arange(-np.ceil(conf["max_offset_s"] * fps[n]), np.ceil(conf["max_offset_s"] * fps[n]) + 1)
             for n in cameras}
    pair_grids = {n: np.arange(-np.ceil(2 * conf["max_offset_s"] * fps[n]),
                               np.ceil(2 * conf["max_offset_s"] * fps[n]) + 1) for n in cameras}
    pairs: list[PairEvidence] = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if not tracks[a] or not tracks[b]:
                continue
            # the RANSAC profile where it is affordable (few tracklets, short clips), else the
            # verified hypotheses; offsets without overlap are not scored either way
            work = len(tracks[a]) * len(tracks[b]) * min(len(pair_grids[b]), 2 * max(
                t.length for t in tracks[a] + tracks[b]))
            method = pair_profile if work <= conf["profile_budget"] else pair_evidence
            score, n, E, k, tau_pair = method(cameras[a], cameras[b], tracks[a], tracks[b], fps[a], fps[b],
                                              pair_grids[b], conf)
            p = PairEvidence(a, b, pair_grids[b], score, n, E, tau_pair)
            _, p.confidence = peak_confidence(pair_grids[b], score)
            p.best = k
            if p.confidence < conf["min_confidence"]:
                p.confidence = 0.0
            pairs.append(p)
            logger.debug("sync pair %s-%s: best %+g frames, confidence %.2f, %d tracklet pairs", a, b,
                         p.best, p.confidence, n)
    usable = [p for p in pairs if p.confidence > 0]
    if not usable:
        warnings.append("no usable motion: no camera pair has moving people seen in both long enough "
                        "to measure a time offset")
        zero = {n: 0.0 for n in cameras}
        return SyncResult(reference, dict(fps), zero, {n: 0 for n in cameras}, {n: 0.0 for n in cameras},
                          {}, pairs, warnings, usable=False)

    def weight(p):
        return p.confidence * np.sqrt(max(float(np.nanmax(p.score)), 0.0))

    inits = [solve_offsets(list(cameras), reference, fps,
                           [(p.camera_a, p.camera_b, p.best / fps[p.camera_b], weight(p)) for p in usable])]
    direct = {n: 0.0 for n in cameras}
    for p in usable:   # each camera straight from its pair with the reference
        if p.camera_a == reference:
            direct[p.camera_b] = p.best / fps[p.camera_b]
        elif p.camera_b == reference:
            direct[p.camera_a] = -p.best / fps[p.camera_b]
    inits.append({n: (direct[n] if np.isfinite(inits[0][n]) else np.nan) for n in cameras})
    # coordinate ascent on the summed (normalised) pair curves from each start; the best end wins
    best_J, offsets_s, evidence = -1.0, inits[0], {}
    for start in inits:
        cur, ev = dict(start), {}
        for _ in range(3):
            for n in cameras:
                if n == reference or not np.isfinite(cur[n]):
                    continue
                curve = camera_curve(n, cur, fps, usable, grids[n])
                if curve.max() > 0:
                    cur[n] = float(grids[n][int(np.argmax(curve))]) / fps[n]
                ev[n] = (grids[n], curve)
        J = _objective(cur, fps, usable)
        if J > best_J:
            best_J, offsets_s, evidence = J, cur, ev
    integer = {n: (int(round(offsets_s[n] * fps[n])) if np.isfinite(offsets_s[n]) else 0) for n in cameras}
    continuous = {n: float(integer[n]) for n in cameras}

    if conf["subframe"]:
        fine = []
        for p in usable:
            k0 = integer[p.camera_b] - integer[p.camera_a] * fps[p.camera_b] / fps[p.camera_a]
            tau = p.tau
            ta, tb, fa, fb = tracks[p.camera_a], tracks[p.camera_b], fps[p.camera_a], fps[p.camera_b]
            selected = _explained_pairs(ta, tb, fa, fb, float(np.round(k0)), p.E, tau, conf)
            if not selected:
                continue
            p.subframe = refine_subframe(selected, fa, fb, float(np.round(k0)), tau, conf)
            if np.isfinite(p.subframe):
                fine.append((p.camera_a, p.camera_b, p.subframe / fps[p.camera_b], weight(p)))
        sub_s = solve_offsets(list(cameras), reference, fps, fine, huber_s=0.5 / max(fps.values()))
        for n in cameras:
            # the sub-frame solution may move a camera to the neighbouring integer (the integer search
            # scores sums over overlaps that change with the offset); never further
            if np.isfinite(sub_s[n]) and abs(sub_s[n] * fps[n] - integer[n]) <= 1.5:
                continuous[n] = sub_s[n] * fps[n]
                integer[n] = int(round(continuous[n]))

    confidence = {}
    for n in cameras:
        if n == reference:
            confidence[n] = 1.0
        elif n in evidence:
            grid, curve = evidence[n]
            confidence[n] = round(peak_confidence(grid, curve)[1], 4)
        else:
            confidence[n] = 0.0
            warnings.append(f"camera {n}: not connected to the reference {reference} by any usable camera "
                            "pair; offset left at 0")
    return SyncResult(reference, dict(fps), continuous, integer, confidence, evidence, pairs, warnings)


# ----------------------------------------------------------------------------- resampling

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


def check_conf(config: dict) -> dict:
    """``config`` over ``default_conf``; InputError for unknown keys."""
    return merge_options(config, default_conf, "sync estimate", option_constraints)
