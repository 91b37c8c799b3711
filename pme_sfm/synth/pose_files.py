"""What one camera's pose files hold, frame chunk by frame chunk (pure numpy, no I/O).

A camera's detections (``observe.observe_camera``) are small arrays even for 30,000 frames; their re-ID
features are not (256 floats each). So the features are made for one chunk of frames at a time, from random
numbers reserved in the order one call for the whole camera would draw them (``AppearanceModel.reserve``):
the pose files are the same whatever the chunk size.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from pme_sfm.scene import PoseFrame
from pme_sfm.synth import observe


@dataclass
class CameraDetections:
    """One camera's GT detections and false detections, and their reserved feature draws."""

    name: str
    obs: observe.CameraObservations
    view: object                    # timing.CameraView: what the camera sees of the people
    spurious: list                  # [(frame, keypoints [17 x 3], parent GT id or -1)], frames increasing
    true_draws: object = None       # appearance.FeatureDraws of the GT detections (None: no features)
    spurious_draws: object = None   # ... of the false detections


def reserve_features(det: CameraDetections, model) -> None:
    """Reserve the camera's feature draws from the model's stream: its GT detections', then its false
    detections' (the order the whole-camera calls drew them in)."""
    if model is None:
        return
    det.true_draws = model.reserve(int(det.obs.detected.sum()))
    if det.spurious:
        det.spurious_draws = model.reserve(len(det.spurious))


def chunk_frames(num_people: int, detections_per_chunk: int = 4000) -> int:
    """Frames per chunk: about ``detections_per_chunk`` people's features at a time."""
    return max(1, detections_per_chunk // max(num_people, 1))


def pose_chunks(det: CameraDetections, model, num_joints: int, order_rng: np.random.Generator,
                frames_per_chunk: int) -> Iterator[tuple[dict[int, PoseFrame], dict[int, np.ndarray]]]:
    """({frame: PoseFrame}, {frame: [P] GT ids, -1 = false}) for consecutive chunks of the camera's frames,
    every frame present (empty frames too), the people of each frame in random order."""
    ff, pp = np.nonzero(det.obs.detected)                         # frame-major: frames increasing
    spurious_frames = np.array([s[0] for s in det.spurious], int)
    for f0 in range(0, det.view.num_frames, frames_per_chunk):
        f1 = min(f0 + frames_per_chunk, det.view.num_frames)
        lo, hi = np.searchsorted(ff, [f0, f1])
        per_frame = _true_detections(det, model, ff[lo:hi], pp[lo:hi], range(f0, f1))
        s_lo, s_hi = np.searchsorted(spurious_frames, [f0, f1])
        _add_spurious(per_frame, det.spurious[s_lo:s_hi], det, model)
        yield _shuffled_frames(per_frame, model is not None, num_joints, order_rng)


def _true_detections(det: CameraDetections, model, ff: np.ndarray, pp: np.ndarray, frames) -> dict[int, list]:
    """{frame: [(keypoints [17 x 3], GT id, feature or None)]} of the detected GT people in ``frames``."""
    obs = det.obs
    feats = None
    if model is not None:
        q = obs.occluder[ff, pp]
        feats = model.features(det.name, ff, pp, obs.view_angle_rad[ff, pp], det.view.gait_phase_rad[ff, pp],
                               obs.occluded_fraction[ff, pp], q,
                               obs.view_angle_rad[ff, np.where(q >= 0, q, 0)], draws=det.true_draws)
    per_frame: dict[int, list] = {f: [] for f in frames}
    for i, (f, p) in enumerate(zip(ff, pp)):
        per_frame[f].append((obs.keypoints[f, p], int(p), None if feats is None else feats[i]))
    return per_frame


def _add_spurious(per_frame: dict[int, list], spurious: list, det: CameraDetections, model) -> None:
    """Append the false detections (GT id -1) to ``per_frame``; a fragment's feature derives from its
    parent's feature in the same frame (no parent there: a ghost's)."""
    if not spurious:
        return
    sf, skp, sparent = zip(*spurious)
    sparent = np.array(sparent)
    sfeats = None
    if model is not None:
        parent_feats = np.zeros((len(sparent), model.dim))
        for k, (f, par) in enumerate(zip(sf, sparent)):
            match = [e[2] for e in per_frame[f] if e[1] == par]
            if match:
                parent_feats[k] = match[0]
            else:
                sparent[k] = -1
        sfeats = model.spurious_features(det.name, sparent, parent_feats, draws=det.spurious_draws)
    for k, (f, kp) in enumerate(zip(sf, skp)):
        per_frame[f].append((kp, -1, None if sfeats is None else sfeats[k]))


def _shuffled_frames(per_frame: dict[int, list], with_features: bool, num_joints: int,
                     rng: np.random.Generator) -> tuple[dict[int, PoseFrame], dict[int, np.ndarray]]:
    """({frame: PoseFrame}, {frame: [P] GT ids}) with the people of each frame in random order."""
    frames, ids = {}, {}
    for f, entries in per_frame.items():
        order = rng.permutation(len(entries))  # file order carries no identity
        entries = [entries[i] for i in order]
        kps = (np.stack([e[0] for e in entries]) if entries
               else np.zeros((0, num_joints, 3)))
        fe = (np.stack([e[2] for e in entries]) if (entries and with_features) else None)
        frames[f] = PoseFrame(keypoints=kps, features=fe)
        ids[f] = np.array([e[1] for e in entries], int)
    return frames, ids
