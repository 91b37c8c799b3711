"""The `reconstruct` stage: camera poses and 3D people from matched 2D joints with COLMAP.

``main(scene_dir, identities_path, out_dir, config) -> out_dir`` reads a scene folder and an
identities.jsonl, and writes (atomically, all or nothing):

```
OUT/sparse/0/            COLMAP model (binary; text too with --text), world frame, metres
OUT/database.db          COLMAP database (one image per camera, joints as keypoints, model units)
OUT/keypoints_index.npz  row i of camera C = (frame, person id, joint) of keypoint / point2D_idx i
OUT/skeletons.jsonl      3D people per frame (COCO-17, world frame, metres)
OUT/joints.ply           all triangulated joints, coloured by person id
OUT/cameras.ply          camera frustums (mesh)
OUT/rig.json             the cameras as one COLMAP rig (pycolmap.read_rig_config)
OUT/cameras.toml         aniposelib / Pose2Sim calibration
OUT/scene_points.ply     with scene features: background SIFT points (image colours) + joints by person
OUT/preview.png          a rendered picture of the points, cameras and people
OUT/report.json          registration, reasons for failures, errors, scale, timings
```

``run_reconstruction`` is the in-memory part (it needs a work folder for COLMAP's database).
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pme_sfm import skeleton
from pme_sfm.geometry import Similarity, camera_center, estimate_essential
from pme_sfm.atomic import disk_full_hint, staged_outputs, write_colmap_model, write_json
from pme_sfm.errors import InputError, StageError
from pme_sfm.options import (BOOL, FRACTION, OBJECT, POSITIVE, TEXT, Items, ListOf, Number, OneOf,
                             merge_options)
from pme_sfm.reconstruction import database, export, mapping, scale, smoothing
from pme_sfm.reconstruction.correspondences import (Observations, all_matches, build_observations, mapping_frames,
                                                    min_score_per_joint, thinnest_spread_px)
from pme_sfm.reconstruction.database import write_database
from pme_sfm.scene import Scene, check_identities, load_scene, read_identities, write_skeletons

logger = logging.getLogger(__name__)

default_conf = {
    "joints": list(skeleton.BODY_JOINTS),  # COCO-17 joints used as correspondences (face joints off)
    "min_score": 0.3,                 # detector confidence a joint needs: a float or 17 floats (COCO-17)
    "joint_noise_px": 3.0,            # expected 2D joint error; every pixel threshold is a multiple of it
    "two_view_max_error": 3.0,        # essential-matrix RANSAC threshold, x joint_noise_px
    "two_view_confidence": 0.9999,    # RANSAC confidence
    "min_num_matches": "auto",        # matched joints for a camera pair to be used; auto = half the median
                                      # pair's matches, clipped to 12..30 (30 on video, lower on one instant)
    "min_num_inliers": "auto",        # two-view inliers for a pair to be used (also the mapper's
                                      # min_num_matches and initial / absolute-pose inliers); auto as above
    "min_inlier_ratio": 0.35,         # ... and at least this fraction of its matches (true pairs 0.43-0.99 on
                                      # pose2sim, Shelf, pizza, synthetic; people who are not the same in both
                                      # views 0.18-0.79: a partial check, see docs/reliability.md)
    "max_mapping_frames": 500,        # the COLMAP database holds the joints of at most this many frames, evenly
                                      # spread (correspondences.mapping_frames); skeletons cover every frame.
                                      # None = every frame. 1000 synthetic frames: mapping 49.8 -> 12.7 s,
                                      # rotation 0.009 -> 0.013 deg (docs/scale.md)
    "mapper": "incremental",          # "incremental" (COLMAP) or "global" (GLOMAP)
    "max_reproj_error": 4.0,          # model points: drop observations beyond this, x joint_noise_px
    "min_track_length": 2,            # model points seen by fewer cameras are dropped; 2 keeps two-view
                                      # joints, which with 4-5 cameras constrain the poses (3 gave 2.02 deg
                                      # instead of 1.75 on pose2sim, 2.04 instead of 1.87 on pizza)
    "triangulation_max_error": 4.0,   # skeleton DLT: views beyond this are dropped, x joint_noise_px
    "min_tri_angle_deg": 2.0,         # skeleton DLT: widest ray pair must open this much
    "skeleton_min_score": 0.1,        # skeleton DLT uses joints down to this score (the SfM keeps min_score)
    "max_gap_frames": 10,             # skeletons: joints missing for <= this many frames are interpolated
    "bone_outlier_rel": 0.3,          # skeletons: drop (then interpolate) joints whose bones deviate > this
                                      # fraction (and > 3 robust sigma) from the person's median; 0 = off
    "median_filter_frames": 5,        # skeletons: centred running median over this many frames (exact on
                                      # monotone motion, removes <= 2-frame jumps); 0/1 = off
    "max_bone_length_cv": 0.08,       # a model whose people's bones vary more than this over time (median
                                      # coefficient of variation) is refused: real people 0.016-0.054, cameras
                                      # that share no person 0.086-1.78 (smoothing.bone_length_cv); None = off
    "skeleton_source": "model",       # "model": COLMAP's points where it has them, robust DLT for the rest;
                                      # "dlt": robust DLT (two-view RANSAC, score-weighted) for every joint
    "fix_left_right": True,           # skeletons: relabel joints whose left/right label is swapped in a view
    "stature_m": 1.75,                # metric scale: the median person is this tall, each person's stature
                                      # from their lower legs (0.246 H) and thighs (0.245 H), Drillis & Contini
    "lower_leg_m": None,              # metres: the paper's rule instead, median knee-ankle = this (the paper
                                      # uses 0.5 m, which over-scales real people: the Shelf GT lower legs
                                      # have a median of 0.39 m; 0.246 x 1.75 m = 0.43 m)
    "camera_distance": None,          # [cam_a, cam_b, metres]: metric scale from a known distance instead
    "world_frame": "camera",          # "camera" (origin camera's frame) or "floor" (z up, floor at z = 0)
    "origin_camera": None,            # camera at the world origin; None = first registered in scene order
    "ankle_height_m": 0.08,           # floor frame: ankle joint centre above the floor
    "fixed_cam_from_world": None,     # {camera: [R 3x3, t 3]} metres: poses fixed (GT protocol); no mapper
    "seed": 0,                        # RANSAC and mapper seed (runs are reproducible)
    "mapper_restarts": 8,             # at most this many mapper runs (seeds seed, seed + 1, ...), stopping
                                      # when two agree (same cameras, observations within 1%) and both
                                      # agree with the two-view geometries; the model that agrees with
                                      # them, registering the most cameras with the most observations, is
                                      # kept (on pose2sim 6 seeds in 10 end in a self-consistent model
                                      # 180 deg off, with 15% fewer observations)
    "max_two_view_disagreement_deg": 30.0,  # a model agrees with the two-view geometries when its relative
                                      # rotations are this close to theirs (median over pairs; right models
                                      # 3-8 deg on the scenes here, depth-reversed ones about 95)
    "mapper_timeout_s": 3600.0,       # one mapper run is stopped after this long (None = no limit)
    "text": False,                    # also write the model as COLMAP text
    "fps": None,                      # frame rate of the TRC files; None = the videos' rate, else 30
    "incremental_options": {},        # overrides for pycolmap.IncrementalPipelineOptions (nested dict)
    "global_options": {},             # overrides for pycolmap.GlobalPipelineOptions (nested dict)
    "overwrite": True,                # replace an existing output folder
    "scene_features": "auto",         # background SIFT in the same images: True, False, "auto" (= when media exist)
    "scene_feature_options": {},      # options of pme_sfm.scene_features (frames, num_frames, max_error_px, ...)
}


_PX = Number(0, 1000, low_open=True)  # a pixel threshold (x joint_noise_px)
option_constraints = {
    "joints": ListOf(Number(0, skeleton.NUM_JOINTS - 1, integer=True), min_length=1,
                     max_length=skeleton.NUM_JOINTS),
    "min_score": (FRACTION, ListOf(FRACTION, length=skeleton.NUM_JOINTS)),
    "joint_noise_px": Number(0, 100, low_open=True),
    "two_view_max_error": _PX,
    "two_view_confidence": Number(0, 1, low_open=True, high_open=True),
    "min_num_matches": (OneOf(("auto",)), Number(5, 10**9, integer=True)),
    "min_num_inliers": (OneOf(("auto",)), Number(5, 10**9, integer=True)),
    "min_inlier_ratio": FRACTION,
    "max_mapping_frames": (Number(2, 10**9, integer=True), None),
    "mapper": OneOf(("incremental", "global")),
    "max_reproj_error": _PX,
    "min_track_length": Number(2, 1000, integer=True),
    "triangulation_max_error": _PX,
    "min_tri_angle_deg": Number(0, 90),
    "skeleton_min_score": FRACTION,
    "max_gap_frames": Number(0, 10**6, integer=True),
    "bone_outlier_rel": Number(0, 10),
    "median_filter_frames": Number(0, 1000, integer=True),
    "max_bone_length_cv": (POSITIVE, None),
    "skeleton_source": OneOf(("model", "dlt")),
    "fix_left_right": BOOL,
    "stature_m": Number(0.3, 3.0),
    "lower_leg_m": (Number(0.05, 1.5), None),
    "camera_distance": (Items((TEXT, TEXT, Number(0, 10**6, low_open=True))), None),
    "world_frame": OneOf(("camera", "floor")),
    "origin_camera": (TEXT, None),
    "ankle_height_m": Number(0, 0.5),
    "fixed_cam_from_world": (OBJECT, None),
    "seed": Number(0, 2**31 - 1, integer=True),
    "mapper_restarts": Number(1, 100, integer=True),
    "max_two_view_disagreement_deg": Number(0, 180, low_open=True),
    "mapper_timeout_s": (POSITIVE, None),
    "text": BOOL,
    "fps": (Number(0, 10**4, low_open=True), None),
    "incremental_options": OBJECT,
    "global_options": OBJECT,
    "overwrite": BOOL,
    "scene_features": (BOOL, OneOf(("auto",))),
    "scene_feature_options": OBJECT,
}


class ReconstructionError(StageError):
    """No camera pair could be reconstructed; the message says which cameras failed and why."""


@dataclass
class Reconstruction:
    """Result of ``run_reconstruction``; poses and skeletons in the output world frame, metres."""

    model: object                                   # pycolmap.Reconstruction
    cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]]
    skeletons: dict[int, dict[int, np.ndarray]]     # {frame: {person id: [17 x 3], NaN = missing}}
    image_ids: dict[str, int]
    observations: Observations                      # the keypoints in the database
    report: dict = field(default_factory=dict)
    scene_rows: object = None                       # database.SceneRows when background SIFT was used


def merge_conf(config: dict | None) -> dict:
    """``default_conf`` updated by ``config``, every value checked against ``option_constraints``
    and the pycolmap overrides against pycolmap's own options (InputError before any work)."""
    conf = merge_options(config, default_conf, "reconstruct", option_constraints)
    from pme_sfm import scene_features

    scene_features.merge_conf(conf["scene_feature_options"])
    for key in ("incremental_options", "global_options"):
        if conf[key]:
            make_options = mapping.incremental_options if key == "incremental_options" else mapping.global_options
            try:
                make_options(1.0, 30, 0, conf[key])
            except (ValueError, TypeError, AttributeError, RuntimeError) as e:
                raise InputError(f"reconstruct: {key} {conf[key]!r} are not pycolmap options ({e})") from None
    return conf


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


def check_camera_names(conf: dict, scene: Scene) -> None:
    names = set(scene.camera_names)
    where = f"{scene.root / 'cameras.json'}"
    if conf["origin_camera"] is not None and conf["origin_camera"] not in names:
        raise InputError(f"origin camera {conf['origin_camera']!r} is not in {where} (cameras: {sorted(names)})")
    if conf["camera_distance"] is not None:
        cd = conf["camera_distance"]
        if len(cd) != 3 or cd[0] not in names or cd[1] not in names or not float(cd[2]) > 0:
            raise InputError(f"camera distance {cd!r}: expected two cameras of {where} "
                             f"({sorted(names)}) and a positive distance in metres")
    if conf["fixed_cam_from_world"]:
        missing = sorted(set(conf["fixed_cam_from_world"]) - names)
        if missing:
            raise InputError(f"fixed camera poses name camera(s) {missing} that are not in {where}")


# ----------------------------------------------------------------------------- the in-memory part

def _camera_diagnostics(obs: Observations, matches, geometries, conf) -> dict[str, dict]:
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


def _failure_reason(cam: str, d: dict, all_counts: dict, conf: dict, other_models: dict) -> str:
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


def _skeletons_from(model, image_keys, obs_all: Observations, cameras, poses, conf):
    """{frame: {id: [17 x 3]}} in the model frame: robust DLT of every joint from the adjusted poses
    (after relabelling left/right swaps); with skeleton_source "model", model points replace it."""
    noise = conf["joint_noise_px"]
    max_err = conf["triangulation_max_error"] * noise
    allk, X, used, _ = mapping.triangulate_keys(obs_all, cameras, poses, max_err, conf["min_tri_angle_deg"])
    swaps: dict[str, int] = {}
    if conf["fix_left_right"]:
        ok = np.isfinite(X).all(1)
        obs_all, swaps = mapping.fix_left_right_swaps(obs_all, cameras, poses, dict(zip(allk[ok], X[ok])),
                                                      max_err)
        if sum(swaps.values()):
            allk, X, used, _ = mapping.triangulate_keys(obs_all, cameras, poses, max_err,
                                                        conf["min_tri_angle_deg"])
    source = np.where(np.isfinite(X).all(1), 2, 0)  # 2 = DLT
    key_to_point = {}
    for pid, key in (mapping.point_keys(model, image_keys).items() if conf["skeleton_source"] == "model" else ()):
        if model.point3D(pid).track.length() >= conf["min_track_length"]:
            key_to_point[key] = model.point3D(pid).xyz
    if key_to_point:
        mk = np.fromiter(key_to_point, np.int64)
        idx = np.searchsorted(allk, mk)
        inside = (idx < len(allk)) & (allk[np.minimum(idx, len(allk) - 1)] == mk)
        pts = np.stack([key_to_point[k] for k in mk])
        X[idx[inside]] = pts[inside]
        source[idx[inside]] = 1  # 1 = model point
    from pme_sfm.reconstruction.correspondences import unpack_keys

    keys = unpack_keys(allk)
    out: dict[int, dict[int, np.ndarray]] = {}
    for (f, p, j), x, s in zip(keys, X, source):
        if s == 0:
            continue
        out.setdefault(int(f), {}).setdefault(int(p), np.full((skeleton.NUM_JOINTS, 3), np.nan))[j] = x
    return out, {"joints_from_model_points": int((source == 1).sum()),
                 "joints_from_dlt": int((source == 2).sum()),
                 "joints_not_triangulated": int((source == 0).sum()),
                 "left_right_relabelled": swaps}


def interpolate_gaps(skeletons: dict[int, dict[int, np.ndarray]], max_gap_frames: int) -> int:
    """Fill joints missing for at most ``max_gap_frames`` consecutive frames of a person by linear
    interpolation between the frames around the gap (in place); returns the number filled."""
    if max_gap_frames <= 0:
        return 0
    filled = 0
    ids = {p for people in skeletons.values() for p in people}
    for pid in ids:
        frames = np.array(sorted(f for f, people in skeletons.items() if pid in people))
        J = np.stack([skeletons[f][pid] for f in frames])  # [F x 17 x 3]
        for j in range(J.shape[1]):
            ok = np.isfinite(J[:, j]).all(1)
            known = np.flatnonzero(ok)
            for a, b in zip(known[:-1], known[1:]):
                if b - a <= 1 or frames[b] - frames[a] - 1 > max_gap_frames:
                    continue
                w = (frames[a + 1:b] - frames[a]) / (frames[b] - frames[a])
                J[a + 1:b, j] = (1 - w)[:, None] * J[a, j] + w[:, None] * J[b, j]
                filled += int(b - a - 1)
        for i, f in enumerate(frames):
            skeletons[f][pid] = J[i]
    return filled


def _map(db_path: Path, work_dir: Path, conf: dict, noise: float, seed: int) -> list:
    """One mapper run with ``seed``; its models, largest first. The mapper runs in a child process
    that Ctrl-C and ``mapper_timeout_s`` end (COLMAP's C++ loop does not return to Python)."""
    import pycolmap

    from pme_sfm import child_process

    overrides = conf["incremental_options"] if conf["mapper"] == "incremental" else conf["global_options"]
    args = (db_path, work_dir, conf["mapper"], noise, conf["min_num_inliers"], seed, overrides,
            int(pycolmap.logging.minloglevel))
    try:
        folders = child_process.call(mapping.map_to_disk, args, timeout_s=conf["mapper_timeout_s"],
                                     what=f"COLMAP's {conf['mapper']} mapper (seed {seed})")
    except child_process.ChildTimeout as e:
        raise ReconstructionError(f"{e}; raise mapper_timeout_s, or check the joints for degenerate input "
                                  "(e.g. every joint at one pixel)") from None
    except StageError as e:
        raise StageError(f"{e}{disk_full_hint(work_dir.parent)}") from None
    return [pycolmap.Reconstruction(folder) for folder in folders]


def _model_size(model, image_ids: dict[str, int], geometries: dict, max_disagreement_deg: float) -> dict:
    """What a mapper run explains, for choosing between runs: whether it agrees with the two-view
    geometries, registered cameras, observations (None: the run made no model)."""
    if model is None:
        return {"registered": 0, "observations": 0, "two_view_rotation_deg": None, "agrees_with_pairs": False}
    disagreement = mapping.two_view_disagreement_deg(mapping.registered_poses(model, image_ids), geometries)
    return {"registered": int(model.num_reg_images()),
            "observations": int(sum(p.track.length() for p in model.points3D.values())),
            "two_view_rotation_deg": None if disagreement is None else round(disagreement, 2),
            "agrees_with_pairs": disagreement is None or disagreement <= max_disagreement_deg}


def _size_key(size: dict) -> tuple[bool, int, int]:
    # A depth-reversed model is wrong everywhere; one registering fewer cameras is right where it is.
    return size["agrees_with_pairs"], size["registered"], size["observations"]


def _runs_agree(runs: list[dict], rel: float = 0.01) -> bool:
    """The two largest runs agree with the two-view geometries, register the same number of cameras
    and explain observations within ``rel``: a further run would not change the choice."""
    a, b = sorted(runs, key=_size_key, reverse=True)[:2]
    return (a["agrees_with_pairs"] and b["agrees_with_pairs"] and a["registered"] == b["registered"]
            and a["observations"] - b["observations"] <= rel * a["observations"])


def run_reconstruction(scene: Scene, identities: dict[tuple[str, int], np.ndarray], work_dir: Path,
                       config: dict | None = None) -> Reconstruction:
    """Correspondences -> database -> mapping -> clean-up -> skeletons -> metric world frame.

    work_dir receives database.db (and mapper scratch in work_dir/.work). Raises
    ``ReconstructionError`` when fewer than two cameras register.
    """
    conf = merge_conf(config)
    work_dir = Path(work_dir)
    noise = float(conf["joint_noise_px"])
    timings: dict[str, float] = {}
    tic = time.perf_counter()

    def lap(name):
        nonlocal tic
        now = time.perf_counter()
        timings[name] = round(now - tic, 3)
        tic = now

    obs_all = build_observations(scene, identities, joints=range(skeleton.NUM_JOINTS), min_score=conf["min_score"])
    obs = obs_all.subset(conf["joints"])
    subset = mapping_frames(obs, conf["max_mapping_frames"])
    if subset is not None:
        logger.info("mapping on %d of the recording's frames (max_mapping_frames), evenly spread; the skeletons "
                    "cover every frame", len(subset))
        obs = obs.frames_subset(subset)
    raw_counts = all_matches(obs, min_num_matches=1)
    shared = {c: max([len(m) for p, m in raw_counts.items() if c in p], default=0) for c in obs.cameras}
    conf = {**conf, **pair_thresholds(conf, raw_counts)}
    matches = {p: m for p, m in raw_counts.items() if len(m) >= conf["min_num_matches"]}
    lap("correspondences_s")

    geometries, degenerate = {}, {}
    for (a, b), m in matches.items():
        spread = min(thinnest_spread_px(obs.xy[a][m[:, 0]]), thinnest_spread_px(obs.xy[b][m[:, 1]]))
        if spread < noise:
            degenerate[f"{a}-{b}"] = round(spread, 3)
            continue
        geo = estimate_essential(scene.cameras[a], scene.cameras[b], obs.xy[a][m[:, 0]], obs.xy[b][m[:, 1]],
                                     max_error_px=conf["two_view_max_error"] * noise,
                                     confidence=conf["two_view_confidence"], seed=conf["seed"])
        n_in = 0 if geo is None else int(geo.inliers.sum())
        logger.debug("pair %s-%s: %d matches, %d inliers", a, b, len(m), n_in)
        # unrelated people fit an essential matrix by chance at a ratio near 0.3, true matches at 0.6+
        if geo is not None and n_in >= conf["min_num_inliers"] and n_in >= conf["min_inlier_ratio"] * len(m):
            geometries[(a, b)] = geo
    lap("two_view_geometry_s")
    if degenerate:
        logger.warning("camera pairs whose matched joints lie on one point or line (spread in px below "
                       "joint_noise_px %g), not used: %s", noise, degenerate)
        if not geometries:
            raise ReconstructionError(f"degenerate input: in every camera pair the matched joints lie on one "
                                      f"point or one line (thinnest spread in px: {degenerate}); check the "
                                      f"pose files in {scene.root / 'poses'}")
    diag = _camera_diagnostics(obs, matches, geometries, conf)

    db_path = work_dir / "database.db"
    # background SIFT first in each image, joints after (database.py documents the row offsets)
    sift = database.scene_feature_rows(scene, False if conf["fixed_cam_from_world"] else conf["scene_features"],
                                       conf["scene_feature_options"])  # fixed poses: joints only
    db_matches, db_geometries = matches, geometries
    if sift is not None:
        db_matches, db_geometries = database.combined_geometries(
            scene.cameras, obs, matches, sift, conf["two_view_max_error"] * noise,
            conf["scene_feature_options"].get("max_error_px", 4.0), conf["min_num_inliers"],
            conf["two_view_confidence"], conf["seed"])
    image_ids = write_database(db_path, scene.cameras, obs, db_matches, db_geometries, scene_rows=sift)
    image_keys = database.image_row_keys(image_ids, obs, sift)
    lap("database_s")

    other_models: dict[str, list[str]] = {}
    restarts: list[dict] = []
    best = None  # the kept run's record (mapper runs only)
    fixed = conf["fixed_cam_from_world"]
    if fixed:
        fixed_poses = {c: (np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3))
                       for c, (R, t) in fixed.items()}
        model = mapping.model_from_fixed_poses(scene.cameras, obs, image_ids, fixed_poses,
                                               conf["triangulation_max_error"] * noise, conf["min_tri_angle_deg"],
                                               conf["min_track_length"])
    else:
        models = []
        for run in range(max(int(conf["mapper_restarts"]), 1) if db_geometries else 0):
            seed = int(conf["seed"]) + run
            run_models = _map(db_path, work_dir / ".work" / f"run{run}", conf, noise, seed)
            restarts.append({"seed": seed, **_model_size(run_models[0] if run_models else None, image_ids,
                                                         db_geometries, conf["max_two_view_disagreement_deg"])})
            if run_models and (best is None or _size_key(restarts[-1]) > _size_key(best)):
                models, best = run_models, restarts[-1]
            if len(restarts) >= 2 and _runs_agree(restarts):
                break  # two runs found the same model: a third would not change the choice
        if restarts:
            logger.info("mapper runs (seed: registered cameras, observations, median deg from the two-view "
                        "rotations): %s", ", ".join(f"{r['seed']}: {r['registered']}, {r['observations']}, "
                                                    f"{r['two_view_rotation_deg']}" for r in restarts))
        if best is not None and not best["agrees_with_pairs"]:
            logger.warning("no mapper run agrees with the camera pairs' two-view geometries (best: %s deg from "
                           "them, median over pairs); the cameras may be depth-reversed (180 deg off). Try more "
                           "mapper_restarts or another seed", best["two_view_rotation_deg"])
        if not models or models[0].num_reg_images() < 2:
            reasons = {c: _failure_reason(c, diag[c], shared, conf, {}) for c in scene.camera_names}
            raise ReconstructionError("no camera pair could be reconstructed: " +
                                      "; ".join(f"{c}: {r}" for c, r in reasons.items()))
        model = models[0]
        for other in models[1:]:
            names = sorted(other.image(i).name for i in other.reg_image_ids())
            for n in names:
                other_models.setdefault(n, [m for m in names if m != n])
    lap("mapping_s")

    stats = mapping.clean_model(model, image_keys, conf["max_reproj_error"] * noise, conf["min_track_length"],
                                constant_poses=bool(fixed))
    poses = mapping.registered_poses(model, image_ids)
    if len(poses) < 2:
        raise ReconstructionError(f"only {sorted(poses)} registered; nothing to reconstruct")
    lap("bundle_adjustment_s")

    obs_skel = build_observations(scene, identities, joints=range(skeleton.NUM_JOINTS),
                                  min_score=np.minimum(min_score_per_joint(conf["min_score"]),
                                                       conf["skeleton_min_score"]))
    skeletons, skel_stats = _skeletons_from(model, image_keys, obs_skel, scene.cameras, poses, conf)
    skel_stats["joints_bone_outliers"] = smoothing.reject_bone_outliers(skeletons, conf["bone_outlier_rel"])
    skel_stats["joints_interpolated"] = interpolate_gaps(skeletons, conf["max_gap_frames"])
    skel_stats["joints_median_filtered"] = smoothing.median_filter(skeletons, conf["median_filter_frames"])
    skel_stats["bone_length_cv"] = cv = smoothing.bone_length_cv(skeletons)
    if cv is not None and conf["max_bone_length_cv"] is not None and cv > conf["max_bone_length_cv"] and not fixed:
        raise ReconstructionError(
            f"the reconstructed people are not rigid: their bones change length by {100 * cv:.0f}% over time "
            f"(median; real people {100 * 0.05:.0f}% or less, max_bone_length_cv {conf['max_bone_length_cv']}): the "
            f"cameras {sorted(poses)} probably do not see the same people, or the matching failed")
    lap("triangulation_s")

    # metric scale and world frame (the fixed poses are already metric, in their own world)
    origin = conf["origin_camera"] or next(c for c in scene.camera_names if c in poses)
    if origin not in poses:
        raise ReconstructionError(f"origin camera {origin} did not register (registered: {sorted(poses)})")
    if fixed:
        factor, scale_info = 1.0, {"method": "fixed_cam_from_world"}
        sim = Similarity()
        frame_info = {"world_frame": "fixed_cam_from_world"}
    else:
        try:
            if conf["camera_distance"] is not None:
                a, b, metres = conf["camera_distance"]
                factor, scale_info = scale.scale_from_camera_distance(poses, a, b, float(metres))
            elif conf["lower_leg_m"] is not None:
                factor, scale_info = scale.scale_from_lower_legs(skeletons, float(conf["lower_leg_m"]))
            else:
                factor, scale_info = scale.scale_from_statures(skeletons, float(conf["stature_m"]))
        except ValueError as e:
            raise ReconstructionError(f"metric scale: {e}") from None
        frame_info = {"world_frame": conf["world_frame"], "origin_camera": origin}
        if conf["world_frame"] == "floor":
            try:
                sim, info = scale.floor_frame(skeletons, poses[origin], factor, conf["ankle_height_m"])
                frame_info.update(info)
            except ValueError as e:
                raise ReconstructionError(f"floor frame: {e}") from None
        else:
            sim = scale.camera_origin_frame(*poses[origin], factor)
        model.transform(sim.to_pycolmap())
        skeletons = {f: {p: sim.apply(j) for p, j in people.items()} for f, people in skeletons.items()}
        poses = mapping.registered_poses(model, image_ids)
    lap("scale_s")

    registered = [c for c in scene.camera_names if c in poses]
    not_registered = {c: _failure_reason(c, diag[c], shared, conf, other_models)
                      for c in scene.camera_names if c not in poses}
    for c, why in not_registered.items():
        logger.warning("camera %s not registered: %s", c, why)
    report = {
        "cameras_registered": registered,
        "cameras_not_registered": not_registered,
        "mapper": "fixed_cam_from_world" if fixed else conf["mapper"],
        "mapper_runs": restarts,
        "mapper_run_kept": None if best is None else best["seed"],
        "mean_reprojection_error_px": float(model.compute_mean_reprojection_error()),
        "num_points3D": int(model.num_points3D()),
        "mean_track_length": float(model.compute_mean_track_length()) if model.num_points3D() else 0.0,
        "num_keypoints": {c: int(len(obs.keys[c])) for c in obs.cameras},
        "mapping_frames": {"rule": "every frame" if subset is None else
                           f"{len(subset)} frames evenly spread (max_mapping_frames)",
                           "frames": None if subset is None else [int(f) for f in subset]},
        "pairs": {f"{a}-{b}": {"matches": int(len(m)),
                               "inliers": int(geometries[(a, b)].inliers.sum()) if (a, b) in geometries else 0}
                  for (a, b), m in raw_counts.items()},
        "cameras": diag,
        "scale_factor": float(factor),
        "scale": scale_info,
        "frame": frame_info,
        "model_cleanup": stats,
        "skeletons": {"num_frames": len(skeletons), **skel_stats},
        "trc": trc_settings(scene, conf["fps"], frame_info["world_frame"]),
        "timings_s": timings,
        "scene_features": database.scene_feature_report(model, image_ids, sift, db_matches, db_geometries),
    }
    return Reconstruction(model=model, cam_from_world=poses, skeletons=skeletons, image_ids=image_ids,
                          observations=obs, report=report, scene_rows=sift)


# ----------------------------------------------------------------------------- the stage

def scene_extent_m(poses) -> float:
    centres = np.stack([camera_center(R, t) for R, t in poses.values()])
    return float(np.linalg.norm(centres.max(0) - centres.min(0)))


DEFAULT_FPS = 30.0


def trc_settings(scene: Scene, fps: float | None, world_frame: str) -> dict:
    """Frame rate and axes of the TRC files: ``fps``, else the videos' rate (when they agree), else
    30; y up when the world frame is the floor's (OpenSim's convention), else the world frame as is."""
    source = "option"
    if fps is None:
        from pme_sfm.media import open_media

        rates = set()
        for cam in scene.camera_names:
            path = scene.media(cam)
            if path is not None and path.is_file():
                rate = open_media(path).info().fps
                if rate:
                    rates.add(round(float(rate), 3))
        if len(rates) == 1:
            fps, source = rates.pop(), "videos"
        else:
            fps, source = DEFAULT_FPS, "default (no single video frame rate; set --fps)"
            logger.info("TRC files at %g fps: %s", fps, "the videos' rates differ" if rates else "no videos")
    axes = "y up (floor frame, z up, turned to y up)" if world_frame == "floor" else f"as the world frame ({world_frame})"
    return {"fps": float(fps), "fps_source": source, "axes": axes}


def write_outputs(res: Reconstruction, cameras, out: Path, text: bool = False) -> None:
    """Every output file of the stage into ``out`` (a temporary folder)."""
    tic = time.perf_counter()
    write_colmap_model(res.model, out / "sparse" / "0")
    if text:
        write_colmap_model(res.model, out / "sparse" / "0_text", text=True)
    export.write_keypoints_index(out / "keypoints_index.npz", database.index_keys(res.observations.keys,
                                                                                   res.scene_rows))
    write_skeletons(out / "skeletons.jsonl", res.skeletons)
    export.write_joints_ply(out / "joints.ply", res.skeletons)
    depth = max(0.05, 0.1 * scene_extent_m(res.cam_from_world))
    export.write_cameras_ply(out / "cameras.ply", cameras, res.cam_from_world, depth_m=depth)
    from pme_sfm import pointcloud

    pointcloud.write_reconstruction_views(out, res.model, res.skeletons, cameras, res.cam_from_world,
                                          res.scene_rows, frustum_size_m=depth)
    ref = res.report.get("frame", {}).get("origin_camera") or next(iter(res.cam_from_world))
    write_json(out / "rig.json", export.rig_config(res.cam_from_world, ref), indent=2)
    meta = {"adjusted": False, "error": res.report["mean_reprojection_error_px"], "units": "metres",
            "source": "pme_sfm reconstruct"}
    (out / "cameras.toml").write_text(export.calibration_toml(cameras, res.cam_from_world, meta))
    trc = res.report["trc"]
    rotation = export.YUP_FROM_ZUP if res.report["frame"]["world_frame"] == "floor" else None
    export.write_trc_files(out / "trc", res.skeletons, trc["fps"], rotation)
    res.report["timings_s"]["export_s"] = round(time.perf_counter() - tic, 3)
    write_json(out / "report.json", res.report, indent=1)


def main(scene_dir, identities_path, out_dir, config: dict | None = None) -> Path:
    """Reconstruct cameras and people into ``out_dir`` (each output appears complete, report.json
    last; other files there, e.g. the matching stage's, stay). Returns ``out_dir``."""
    conf = merge_conf(config)
    scene = load_scene(scene_dir)
    identities = read_identities(identities_path)
    check_camera_names(conf, scene)
    check_identities(Path(identities_path), identities, scene)
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    with staged_outputs(out_dir, overwrite=conf["overwrite"], inputs=[scene_dir, identities_path],
                        expected=["sparse", "skeletons.jsonl", "report.json"]) as tmp:
        res = run_reconstruction(scene, identities, tmp, conf)
        shutil.rmtree(tmp / ".work", ignore_errors=True)
        write_outputs(res, scene.cameras, tmp, text=conf["text"])
    logger.info("reconstruct: %d/%d cameras registered, %d points, reprojection %.2f px, scale x%.4g, "
                "%.1f s -> %s", len(res.report["cameras_registered"]), len(scene.camera_names),
                res.report["num_points3D"], res.report["mean_reprojection_error_px"],
                res.report["scale_factor"], time.perf_counter() - t0, out_dir)
    return out_dir


def read_fixed_cameras(path: str | Path) -> dict:
    """A gt/cameras.json-style file {"cameras": {name: {"R", "t"}}} -> fixed_cam_from_world."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        return {n: [np.asarray(c["R"], float).reshape(3, 3).tolist(), np.asarray(c["t"], float).reshape(3).tolist()]
                for n, c in data["cameras"].items()}
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{path}: expected {{\"cameras\": {{name: {{\"R\": 3x3, \"t\": 3}}}}}} ({e})") from None


def add_arguments(parser) -> None:
    parser.add_argument("scene", type=Path, help="scene folder (cameras.json, poses/)")
    parser.add_argument("--identities", type=Path, default=None,
                        help="identities.jsonl from `pme-sfm match` (default: SCENE/identities.jsonl)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    parser.add_argument("--mapper", choices=("incremental", "global"), default=default_conf["mapper"])
    parser.add_argument("--joint-noise-px", type=float, default=default_conf["joint_noise_px"],
                        help="expected 2D joint error; scales every pixel threshold")
    parser.add_argument("--min-score", type=float, default=default_conf["min_score"],
                        help="detector confidence a joint needs to be used")
    parser.add_argument("--face-joints", action="store_true", help="use the face joints as correspondences too")
    parser.add_argument("--stature-m", type=float, default=default_conf["stature_m"],
                        help="metric scale: the people's median height in metres, measured on their legs")
    parser.add_argument("--lower-leg-m", type=float, default=None,
                        help="metric scale from the median knee-ankle length in metres instead (the paper's rule)")
    parser.add_argument("--camera-distance", nargs=3, metavar=("CAM_A", "CAM_B", "METRES"), default=None,
                        help="metric scale from a known distance between two cameras instead")
    parser.add_argument("--world-frame", choices=("camera", "floor"), default=default_conf["world_frame"],
                        help="camera: the origin camera's frame; floor: z up, floor at z = 0")
    parser.add_argument("--origin-camera", default=None, help="camera at the origin (default: the first registered)")
    parser.add_argument("--fixed-cameras", type=Path, default=None,
                        help="cameras.json with world->camera R, t (metres) to keep fixed (e.g. SCENE/gt/cameras.json)")
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate of the TRC files (default: the videos' rate, else 30)")
    parser.add_argument("--seed", type=int, default=default_conf["seed"])
    parser.add_argument("--text", action="store_true", help="also write the model as COLMAP text (sparse/0_text)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    parser.add_argument("--scene-features", action=argparse.BooleanOptionalAction, default=None,
                        help="background SIFT of the media in the same images as the joints "
                             "(default: on when the scene has videos/ or images/)")


def parse_camera_distance(values: list[str]) -> list:
    """``--camera-distance CAM_A CAM_B METRES`` -> [cam_a, cam_b, metres] (the ``camera_distance`` option)."""
    a, b, metres = values
    try:
        return [a, b, float(metres)]
    except ValueError:
        raise InputError(f"--camera-distance: {metres!r} is not a distance in metres") from None


def cli(args) -> int:
    identities = args.identities or args.scene / "identities.jsonl"
    config = {"mapper": args.mapper, "joint_noise_px": args.joint_noise_px, "min_score": args.min_score,
              "stature_m": args.stature_m, "lower_leg_m": args.lower_leg_m, "world_frame": args.world_frame,
              "origin_camera": args.origin_camera, "seed": args.seed, "text": args.text, "fps": args.fps,
              "overwrite": args.overwrite}
    if args.scene_features is not None:
        config["scene_features"] = args.scene_features
    if args.face_joints:
        config["joints"] = list(range(skeleton.NUM_JOINTS))
    if args.camera_distance:
        config["camera_distance"] = parse_camera_distance(args.camera_distance)
    if args.fixed_cameras:
        config["fixed_cam_from_world"] = read_fixed_cameras(args.fixed_cameras)
    try:
        out = main(args.scene, identities, args.output, config)
    except ReconstructionError as e:
        logger.error("reconstruct failed, nothing written: %s", e)
        return 1
    report = json.loads((out / "report.json").read_text())
    for cam, why in report["cameras_not_registered"].items():
        logger.warning("%s: not registered: %s", cam, why)
    return 0
