"""Time offsets between unsynchronised static cameras, from the people's own motion (no I/O).

This module is the driver (``estimate_offsets``) and the options; the parts live next to it:
``timesync_tracks`` (tracklets as signals in time), ``timesync_epipolar`` (a pair's score against
offset), ``timesync_graph`` (consistency over the camera graph), ``timesync_subframe`` and
``timesync_resample`` (poses on the reference timeline). Their public names are re-exported here.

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

from pme_sfm.options import BOOL, FRACTION, Kind, ListOf, Number, merge_options
from pme_sfm.scene import Camera, PoseFrame
from pme_sfm.sync.epipolar import (fit_essential, pair_evidence, pair_profile,  # noqa: F401 (re-exported)
                                       ransac_essential, refine_essential_rt, score_with)
from pme_sfm.sync.graph import PairEvidence, integer_offsets, peak_confidence, solve_offsets  # noqa: F401
from pme_sfm.sync.resample import resample_poses  # noqa: F401 (re-exported)
from pme_sfm.sync.subframe import refine_subframe, subframe_offsets  # noqa: F401
from pme_sfm.sync.tracks import (Tracklet, make_tracklets, sample_track,  # noqa: F401 (re-exported)
                                     sample_track_kernel, smooth_track)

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


def _pair_evidences(cameras: dict[str, Camera], names: list[str], tracks: dict[str, list[Tracklet]],
                    fps: dict[str, float], pair_grids: dict[str, np.ndarray], conf: dict) -> list[PairEvidence]:
    """Score against offset of every camera pair with tracklets in both."""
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
    return pairs


def _grid(fps: float, max_offset_s: float) -> np.ndarray:
    return np.arange(-np.ceil(max_offset_s * fps), np.ceil(max_offset_s * fps) + 1)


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
    grids = {n: _grid(fps[n], conf["max_offset_s"]) for n in cameras}
    pair_grids = {n: _grid(fps[n], 2 * conf["max_offset_s"]) for n in cameras}
    pairs = _pair_evidences(cameras, names, tracks, fps, pair_grids, conf)
    usable = [p for p in pairs if p.confidence > 0]
    if not usable:
        warnings.append("no usable motion: no camera pair has moving people seen in both long enough "
                        "to measure a time offset")
        zero = {n: 0.0 for n in cameras}
        return SyncResult(reference, dict(fps), zero, {n: 0 for n in cameras}, {n: 0.0 for n in cameras},
                          {}, pairs, warnings, usable=False)
    offsets_s, evidence = integer_offsets(list(cameras), reference, fps, usable, grids)
    integer = {n: (int(round(offsets_s[n] * fps[n])) if np.isfinite(offsets_s[n]) else 0) for n in cameras}
    continuous = {n: float(integer[n]) for n in cameras}
    if conf["subframe"]:
        continuous, integer = subframe_offsets(list(cameras), reference, fps, usable, tracks, integer, conf)
    confidence = {}
    for n in cameras:
        if n == reference:
            confidence[n] = 1.0
        elif n in evidence:
            confidence[n] = round(peak_confidence(*evidence[n])[1], 4)
        else:
            confidence[n] = 0.0
            warnings.append(f"camera {n}: not connected to the reference {reference} by any usable camera "
                            "pair; offset left at 0")
    return SyncResult(reference, dict(fps), continuous, integer, confidence, evidence, pairs, warnings)


def check_conf(config: dict) -> dict:
    """``config`` over ``default_conf``; InputError for unknown keys."""
    return merge_options(config, default_conf, "sync estimate", option_constraints)
