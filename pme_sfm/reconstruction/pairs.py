"""Steps 1 and 2 of ``reconstruct``: joint correspondences, then the camera pairs verified by
their two-view geometry (with the check against degenerate pairs), and per camera the figures
that explain a failure to register (no I/O)."""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pme_sfm.errors import ReconstructionError
from pme_sfm.geometry import PairGeometry, estimate_essential
from pme_sfm.reconstruction.correspondences import (Observations, adjustment_frames, all_matches, build_observations,
                                                    mapping_frames, thinnest_spread_px)
from pme_sfm.scene import Scene
from pme_sfm.threads import num_threads, thread_map

logger = logging.getLogger(__name__)


@dataclass
class Correspondences:
    """The joints the SfM uses and their matches between cameras."""

    observations: Observations                       # the correspondence joints of the mapping frames
    mapping_frames: np.ndarray | None                # [F] the frames kept (None = every frame)
    raw_matches: dict[tuple[str, str], np.ndarray]   # {(a, b): [M x 2] rows} every pair with a match
    matches: dict[tuple[str, str], np.ndarray]       # ... the pairs with min_num_matches
    shared: dict[str, int]                           # {camera: its most matches with one other camera}
    thresholds: dict[str, int]                       # min_num_matches / min_num_inliers, "auto" resolved
    adjustment_observations: Observations | None = None  # the joints of the final BA's frames (final_ba_frames)


@dataclass
class VerifiedPairs:
    """The camera pairs whose matches fit a two-view geometry."""

    geometries: dict[tuple[str, str], PairGeometry]  # cam_b_from_cam_a of the verified pairs
    degenerate: dict[str, float]                     # {"a-b": thinnest spread px} pairs left out
    diagnostics: dict[str, dict]                     # per camera (``camera_diagnostics``)


def pair_thresholds(conf: dict, raw_matches: dict) -> dict:
    """min_num_matches / min_num_inliers with "auto" resolved from the pairs' match counts.

    Video gives thousands of joint matches per pair (auto = 30, COLMAP-like); a single instant
    of 4 people gives 15-27, which a fixed 30 would reject outright.
    """
    counts = [len(m) for m in raw_matches.values() if len(m)]
    auto = int(np.clip(round(0.5 * np.median(counts)), 12, 30)) if counts else 30
    out = {}
    for key in ("min_num_matches", "min_num_inliers"):  # checked by option_constraints
        out[key] = auto if conf[key] == "auto" else int(conf[key])
    return out


def find_correspondences(scene: Scene, identities: dict[tuple[str, int], np.ndarray], conf: dict) -> Correspondences:
    """Joints of the people with an id, their matches, and the pair thresholds resolved."""
    obs = build_observations(scene, identities, joints=conf["joints"], min_score=conf["min_score"])
    subset = mapping_frames(obs, conf["max_mapping_frames"])
    adjust = adjustment_frames(obs, subset, conf["final_ba_frames"])
    adjustment_obs = None if adjust is None else obs.frames_subset(adjust)
    if subset is not None:
        logger.info("mapping on %d of the recording's frames (max_mapping_frames), evenly spread; the skeletons "
                    "cover every frame", len(subset))
        obs = obs.frames_subset(subset)
    raw_counts = all_matches(obs, min_num_matches=1)
    shared = {c: max([len(m) for p, m in raw_counts.items() if c in p], default=0) for c in obs.cameras}
    thresholds = pair_thresholds(conf, raw_counts)
    matches = {p: m for p, m in raw_counts.items() if len(m) >= thresholds["min_num_matches"]}
    return Correspondences(obs, subset, raw_counts, matches, shared, thresholds, adjustment_obs)


def verify_pairs(scene: Scene, corr: Correspondences, conf: dict) -> VerifiedPairs:
    """Two-view geometry of every matched pair; pairs whose joints lie on one point or line, with too
    few inliers or too low an inlier ratio are left out. ``conf`` holds the resolved thresholds."""
    obs, noise = corr.observations, float(conf["joint_noise_px"])
    geometries, degenerate = {}, {}

    def verify(pair):
        (a, b), m = pair
        spread = min(thinnest_spread_px(obs.xy[a][m[:, 0]]), thinnest_spread_px(obs.xy[b][m[:, 1]]))
        if spread < noise:
            return spread, None
        return spread, estimate_essential(scene.cameras[a], scene.cameras[b], obs.xy[a][m[:, 0]],
                                          obs.xy[b][m[:, 1]], max_error_px=conf["two_view_max_error"] * noise,
                                          confidence=conf["two_view_confidence"], seed=conf["seed"])

    # OpenCV's RANSAC is deterministic per call and releases the GIL: pairs in threads, the same results
    results = thread_map(verify, corr.matches.items(), num_threads(conf.get("threads")))
    for ((a, b), m), (spread, geo) in zip(corr.matches.items(), results):
        if spread < noise:
            degenerate[f"{a}-{b}"] = round(spread, 3)
            continue
        n_in = 0 if geo is None else int(geo.inliers.sum())
        logger.debug("pair %s-%s: %d matches, %d inliers", a, b, len(m), n_in)
        # unrelated people fit an essential matrix by chance at a ratio near 0.3, true matches at 0.6+
        if geo is not None and n_in >= conf["min_num_inliers"] and n_in >= conf["min_inlier_ratio"] * len(m):
            geometries[(a, b)] = geo
    if degenerate:
        logger.warning("camera pairs whose matched joints lie on one point or line (spread in px below "
                       "joint_noise_px %g), not used: %s", noise, degenerate)
        if not geometries:
            raise ReconstructionError(f"degenerate input: in every camera pair the matched joints lie on one "
                                      f"point or one line (thinnest spread in px: {degenerate}); check the "
                                      f"pose files in {scene.root / 'poses'}")
    return VerifiedPairs(geometries, degenerate, camera_diagnostics(obs, corr.matches, geometries, conf))


def camera_diagnostics(obs: Observations, matches, geometries, conf) -> dict[str, dict]:
    """Per camera: keypoints, people, pairs with matches, most matches with a camera, verified pairs."""
    diag = {}
    for cam in obs.cameras:
        pairs = {tuple(sorted(p)): m for p, m in matches.items() if cam in p}
        best_matches = max((len(m) for m in pairs.values()), default=0)
        verified = [p for p in pairs if geometries.get(p) is not None
                    and geometries[p].inliers.sum() >= conf["min_num_inliers"]]
        diag[cam] = {"num_keypoints": int(len(obs.keys[cam])),
                     "num_people": int(len(np.unique(obs.keys[cam][:, 1]))) if len(obs.keys[cam]) else 0,
                     "pairs_with_matches": len(pairs), "max_matches_with_a_camera": int(best_matches),
                     "verified_pairs": len(verified)}
    return diag


def failure_reason(cam: str, d: dict, all_counts: dict, conf: dict, other_models: dict) -> str:
    """Why camera ``cam`` did not register, from its diagnostics ``d`` (``camera_diagnostics``),
    its most matches with one camera (``all_counts``) and the other models' cameras."""
    if d["num_keypoints"] == 0:
        return "no matched joints above the score threshold (no person with an id, or min_score too high)"
    if all_counts.get(cam, 0) == 0:
        return "shares no matched people with the other cameras"
    if d["pairs_with_matches"] == 0:
        return (f"too few joints shared with any other camera (at most {all_counts[cam]}, "
                f"need min_num_matches = {conf['min_num_matches']})")
    if d["verified_pairs"] == 0:
        return ("two-view geometry failed with every other camera (too few inliers; people all on one side, "
                "or joint_noise_px too small?)")
    if cam in other_models:
        return f"registered only in a separate model with {other_models[cam]} (not connected to the main one)"
    return "the mapper could not register it (too few 2D-3D correspondences with the registered cameras)"
