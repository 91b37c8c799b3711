"""One appearance feature per short track (paper Sec. 3.1, "Max of sign voting").

Re-ID features flip sign in single dimensions from frame to frame (the network is
over-sensitive to small pixel changes), so averaging or taking the max over a track
mixes wrong-signed values in. "Max of sign voting" keeps, per dimension, only the
elements of the sign most of the track agrees on and takes the largest magnitude
among them.

Methods (``TRACK_FEATURE_METHODS``), all followed by L2 normalisation:
- ``"max_sign_voting"`` (default, the paper's): s = dominant sign by vote, value = s * max |y| over
  the elements with sign s.
- ``"mean_sign_voting"``: s * mean |y| over the elements with sign s.
- ``"mean"``: element-wise mean over the track.
- ``"max"``: element-wise (signed) maximum over the track.
- ``"none"``: no tracking, each detection keeps its own feature.

Vote tie-breaking (as many positive as negative elements, e.g. a track of two frames
that disagree): the sign of the sum of the dimension's values wins, i.e. the side with
the larger total magnitude; an exact zero sum gives +. Exact zeros do not vote. A
dimension that is zero throughout stays 0.

Pure numpy, no I/O.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np

TRACK_FEATURE_METHODS = ("max_sign_voting", "mean_sign_voting", "mean", "max", "none")


def l2_normalize(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """x / ||x|| along ``axis``; all-zero vectors stay zero."""
    x = np.asarray(x, dtype=float)
    norm = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(norm, 1e-12)


def dominant_sign(features: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per-dimension sign by vote. features [N x T x D], mask [N x T] -> [N x D] in {-1, +1}."""
    features = np.asarray(features, dtype=float)
    if mask is None:
        mask = np.ones(features.shape[:2], dtype=bool)
    valid = np.asarray(mask, bool)[..., None]
    pos = ((features > 0) & valid).sum(axis=1)
    neg = ((features < 0) & valid).sum(axis=1)
    total = np.where(valid, features, 0.0).sum(axis=1)
    # Tie: the side with the larger total magnitude (sign of the sum), exact zero -> +.
    tie_sign = np.where(total < 0, -1.0, 1.0)
    return np.where(pos > neg, 1.0, np.where(neg > pos, -1.0, tie_sign))


def pool_track_features(features: np.ndarray, mask: np.ndarray | None = None,
                        method: str = "max_sign_voting") -> np.ndarray:
    """Pool the features of each track into one L2-normalised feature.

    features: [N x T x D] (N tracks padded to T frames) or [T x D] (one track).
    mask: [N x T] (or [T]) True where a frame holds a real feature; None = all valid.
    method: one of ``TRACK_FEATURE_METHODS`` except "none".
    Returns [N x D] (or [D] for a single track).
    """
    if method not in TRACK_FEATURE_METHODS or method == "none":
        raise ValueError(f"{method=} but expected one of {TRACK_FEATURE_METHODS[:-1]} "
                         "('none' has no pooling).")
    features = np.asarray(features, dtype=float)
    single = features.ndim == 2
    if single:
        features = features[None]
        mask = None if mask is None else np.asarray(mask, bool)[None]
    if features.ndim != 3:
        raise ValueError(f"{features.shape=} but expected (N, T, D) or (T, D).")
    if mask is None:
        mask = np.ones(features.shape[:2], dtype=bool)
    mask = np.asarray(mask, bool)
    if mask.shape != features.shape[:2]:
        raise ValueError(f"{mask.shape=} but expected {features.shape[:2]} (N, T).")
    if not mask.any(axis=1).all():
        raise ValueError("every track needs at least one valid frame in mask.")
    valid = mask[..., None]
    count = mask.sum(axis=1)[:, None]

    if method == "mean":
        pooled = np.where(valid, features, 0.0).sum(axis=1) / count
    elif method == "max":
        pooled = np.where(valid, features, -np.inf).max(axis=1)
    else:
        sign = dominant_sign(features, mask)  # [N x D]
        agrees = valid & (np.sign(features) == sign[:, None, :])
        magnitude = np.abs(features)
        if method == "max_sign_voting":
            size = np.where(agrees, magnitude, 0.0).max(axis=1)
        else:  # mean_sign_voting
            n_agree = agrees.sum(axis=1)
            size = np.where(agrees, magnitude, 0.0).sum(axis=1) / np.maximum(n_agree, 1)
        pooled = sign * size
    out = l2_normalize(pooled)
    return out[0] if single else out


def detection_track_features(poses: dict[str, dict[int, "object"]],
                             tracks: Iterable | None, method: str = "max_sign_voting"
                             ) -> dict[tuple[str, int], np.ndarray]:
    """The feature each detection is clustered with: its track's pooled feature.

    poses: {camera: {frame: PoseFrame}} with ``features`` [P x D] (frames without features
        are skipped).
    tracks: tracks (``tracking.Track``: camera, frames, detections) covering the detections;
        detections in no track keep their own feature. Ignored when method == "none".
    Returns {(camera, frame): [P x D]} L2-normalised (``track_feature_table`` row by row).
    """
    table, rows = track_feature_table(poses, tracks, method)
    return {key: table[r] for key, r in rows.items()}


def track_feature_table(poses: dict[str, dict[int, "object"]], tracks: Iterable | None,
                        method: str = "max_sign_voting", chunk_tracks: int = 1024
                        ) -> tuple[np.ndarray, dict[tuple[str, int], np.ndarray]]:
    """``detection_track_features`` as one row per track: (table [M x D], {(camera, frame): [P] row of each
    detection}). The detections of a track share its row, so a long recording holds one feature per track,
    not one per detection (256 floats each), and the tracks are pooled ``chunk_tracks`` at a time (the
    pooling is per track: the same numbers whatever the chunk)."""
    if method not in TRACK_FEATURE_METHODS:
        raise ValueError(f"{method=} but expected one of {TRACK_FEATURE_METHODS}.")
    keys = [(cam, f) for cam, frames in poses.items() for f, pf in frames.items()
            if pf.features is not None and len(pf)]
    rows = {key: np.full(len(poses[key[0]][key[1]]), -1, dtype=np.int64) for key in keys}
    if not keys:
        return np.zeros((0, 0)), rows
    dim = poses[keys[0][0]][keys[0][1]].features.shape[1]
    tracks = [] if method == "none" or not tracks else \
        [t for t in tracks if all((t.camera, f) in rows for f in t.frames)]
    parts = []
    for start in range(0, len(tracks), chunk_tracks):
        chunk = tracks[start:start + chunk_tracks]
        # each file's features normalised as one array, as the per-detection features always were
        unit = {key: l2_normalize(poses[key[0]][key[1]].features)
                for key in dict.fromkeys((t.camera, f) for t in chunk for f in t.frames)}
        length = max(len(t) for t in chunk)
        stacked = np.zeros((len(chunk), length, dim))
        mask = np.zeros((len(chunk), length), dtype=bool)
        for n, t in enumerate(chunk):
            for s, (f, d) in enumerate(zip(t.frames, t.detections)):
                stacked[n, s] = unit[(t.camera, f)][d]  # pooled after L2 normalisation, as the paper
                rows[(t.camera, f)][d] = start + n
            mask[n, :len(t)] = True
        parts.append(pool_track_features(stacked, mask, method))
    # detections in no track keep their own feature
    next_row = len(tracks)
    for key in keys:
        alone = np.flatnonzero(rows[key] < 0)
        if len(alone):
            parts.append(l2_normalize(poses[key[0]][key[1]].features)[alone])
            rows[key][alone] = next_row + np.arange(len(alone))
            next_row += len(alone)
    return (np.concatenate(parts) if parts else np.zeros((0, dim))), rows
