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

``run_reconstruction`` is the in-memory part (it needs a work folder for COLMAP's database), a
driver of named steps, each returning a typed result that holds what later steps need:

1. ``pairs.find_correspondences`` -> ``Correspondences`` (joints, matches, pair thresholds)
2. ``pairs.verify_pairs`` -> ``VerifiedPairs`` (two-view geometries, degenerate pairs, per camera figures)
3. ``database.build_database`` -> ``ColmapDatabase`` (+ background SIFT)
4. ``restarts.map_cameras`` -> ``MapperRuns`` (mapper in a child process; one run, or until two agree)
5. ``mapping.refine_model`` -> ``Refinement`` (merged tracks, bundle adjustment, pruned points), then
   ``final_adjustment`` (long recordings: cameras adjusted over more frames than the mapper saw)
6. ``triangulate_people`` -> ``People`` (``skeletons``: DLT, left/right repair, clean-up, rigidity check)
7. ``scale.metric_world_frame`` -> ``WorldFrame`` (metric scale, world frame, origin camera)
8. ``outputs.report_of`` / ``outputs.write_outputs`` (report.json written from the results)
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

from pme_sfm import child_process, skeleton
from pme_sfm.atomic import staged_outputs
from pme_sfm.errors import InputError, ReconstructionError
from pme_sfm.options import (BOOL, command_line_options, FRACTION, OBJECT, POSITIVE, TEXT, Items, ListOf, Number, OneOf,
                             merge_options)
from pme_sfm.export import outputs
from pme_sfm.reconstruction import mapping
from pme_sfm.reconstruction.correspondences import Observations, min_score_per_joint
from pme_sfm.reconstruction.database import build_database, check_scene_feature_media
from pme_sfm.reconstruction.final_adjustment import final_adjustment
from pme_sfm.reconstruction.joints2d import clean_tracklet_joints
from pme_sfm.reconstruction.pairs import find_correspondences, verify_pairs
from pme_sfm.reconstruction.restarts import map_cameras
from pme_sfm.reconstruction.scale import metric_world_frame
from pme_sfm.reconstruction.skeletons import clean_people, triangulate_people
from pme_sfm.scene import Scene, check_identities, load_scene, read_fixed_cameras, read_identities
from pme_sfm.processes import num_processes
from pme_sfm.usage import StepLaps, peak_memory_mb

logger = logging.getLogger(__name__)

default_conf = {
    "joints": list(skeleton.BODY_JOINTS),  # COCO-17 joints used as correspondences (face joints off)
    "min_score": 0.3,                 # detector confidence a joint needs: a float or 17 floats (COCO-17)
    "joint_noise_px": 3.0,            # expected 2D joint error; every pixel threshold is a multiple of it
    "two_view_max_error": 3.0,        # essential-matrix RANSAC threshold, x joint_noise_px
    "two_view_confidence": 0.9999,    # RANSAC confidence
    "threads": 0,                     # camera pairs verified in this many threads (0 = CPU cores)
    "processes": 0,                   # reading the pose files and triangulating every frame (chunks of
                                      # frames) in this many forked processes (0 = CPU cores, 1 = here)
    "min_num_matches": "auto",        # matched joints for a camera pair to be used; auto = half the median
                                      # pair's matches, clipped to 12..30 (30 on video, lower on one instant)
    "min_num_inliers": "auto",        # two-view inliers for a pair to be used (also the mapper's
                                      # min_num_matches and initial / absolute-pose inliers); auto as above
    "min_inlier_ratio": 0.35,         # ... and at least this fraction of its matches (true pairs 0.43-0.99 on
                                      # pose2sim, Shelf, pizza, synthetic; people who are not the same in both
                                      # views 0.18-0.79: a partial check, see docs/reliability.md)
    "max_mapping_frames": 100,        # the COLMAP database holds the joints of at most this many frames, evenly
                                      # spread (correspondences.mapping_frames); skeletons cover every frame,
                                      # and the final BA (final_ba_frames) refines the cameras on more. None =
                                      # every frame. Shelf (301 frames): mapper CPU 7.6 -> 1.7 s, rotation
                                      # 0.532 -> 0.476 deg; 3000 synthetic frames 0.006 deg (docs/scale.md)
    "final_ba_frames": 3000,          # longer recordings: cameras and the joints of this many frames (evenly
                                      # spread) bundle-adjusted from the mapper's cameras (final_adjustment);
                                      # None = off. Skipped when the mapper saw every frame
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
                                      # that share no person 0.086-1.78 (skeletons.bone_length_cv); None = off
    "skeleton_source": "model",       # "model": COLMAP's points where it has them, robust DLT for the rest;
                                      # "dlt": robust DLT (two-view RANSAC, score-weighted) for every joint
    "fix_left_right": True,           # skeletons: relabel joints whose left/right label is swapped in a view
    "fix_2d_flips": False,            # before everything: relabel a tracklet's limbs whose left/right labels
                                      # flip against its neighbouring frames (joints2d; docs/results.md)
    "smooth_2d_frames": 0,            # before everything: running median of each tracklet's 2D joints over
                                      # this many frames (joints2d); 0/1 = off (docs/results.md)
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
                                      # agree with the two-view geometries, or after one run that is
                                      # enough (single_run_min_observations); the model that agrees with
                                      # them, registering the most cameras with the most observations, is
                                      # kept (on pose2sim 6 seeds in 10 end in a self-consistent model
                                      # 180 deg off, with 15% fewer observations)
    "single_run_min_observations": 2000,  # one mapper run is enough when it registers every camera of a
                                      # verified pair, agrees with their geometries and explains this many
                                      # joint observations (None = always two that agree; docs/scale.md)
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
    "scene_feature_options": {},      # options of pme_sfm.reconstruction.scene_features (frames, num_frames, max_error_px, ...)
}


_PX = Number(0, 1000, low_open=True)  # a pixel threshold (x joint_noise_px)
option_constraints = {
    "joints": ListOf(Number(0, skeleton.NUM_JOINTS - 1, integer=True), min_length=1,
                     max_length=skeleton.NUM_JOINTS),
    "min_score": (FRACTION, ListOf(FRACTION, length=skeleton.NUM_JOINTS)),
    "joint_noise_px": Number(0, 100, low_open=True),
    "two_view_max_error": _PX,
    "two_view_confidence": Number(0, 1, low_open=True, high_open=True),
    "threads": Number(0, 1024, integer=True),
    "processes": Number(0, 1024, integer=True),
    "min_num_matches": (OneOf(("auto",)), Number(5, 10**9, integer=True)),
    "min_num_inliers": (OneOf(("auto",)), Number(5, 10**9, integer=True)),
    "min_inlier_ratio": FRACTION,
    "max_mapping_frames": (Number(2, 10**9, integer=True), None),
    "final_ba_frames": (Number(2, 10**9, integer=True), None),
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
    "fix_2d_flips": BOOL,
    "smooth_2d_frames": Number(0, 1000, integer=True),
    "stature_m": Number(0.3, 3.0),
    "lower_leg_m": (Number(0.05, 1.5), None),
    "camera_distance": (Items((TEXT, TEXT, Number(0, 10**6, low_open=True))), None),
    "world_frame": OneOf(("camera", "floor")),
    "origin_camera": (TEXT, None),
    "ankle_height_m": Number(0, 0.5),
    "fixed_cam_from_world": (OBJECT, None),
    "seed": Number(0, 2**31 - 1, integer=True),
    "mapper_restarts": Number(1, 100, integer=True),
    "single_run_min_observations": (Number(1, 10**12, integer=True), None),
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


@dataclass
class Reconstruction:
    """Result of ``run_reconstruction``; poses and skeletons in the output world frame, metres."""

    model: object                                   # pycolmap.Reconstruction
    cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]]
    skeletons: dict[int, dict[int, np.ndarray]]     # {frame: {person id: [17 x 3]}, NaN = missing}
    image_ids: dict[str, int]
    observations: Observations                      # the keypoints in the database
    world_frame: str = "camera"                     # "camera", "floor" or "fixed_cam_from_world"
    origin_camera: str | None = None                # the camera at the origin (None with fixed poses)
    trc_fps: float = outputs.DEFAULT_FPS             # frame rate of the TRC files
    report: dict = field(default_factory=dict)      # report.json, written from the steps' results
    scene_rows: object = None                       # database.SceneRows when background SIFT was used


def merge_conf(config: dict | None) -> dict:
    """``default_conf`` updated by ``config``, every value checked against ``option_constraints``
    and the pycolmap overrides against pycolmap's own options (InputError before any work)."""
    conf = merge_options(config, default_conf, "reconstruct", option_constraints)
    from pme_sfm.reconstruction import scene_features

    scene_features.merge_conf(conf["scene_feature_options"])
    for key in ("incremental_options", "global_options"):
        if conf[key]:
            make_options = mapping.incremental_options if key == "incremental_options" else mapping.global_options
            try:
                make_options(1.0, 30, 0, conf[key])
            except (ValueError, TypeError, AttributeError, RuntimeError) as e:
                raise InputError(f"reconstruct: {key} {conf[key]!r} are not pycolmap options ({e})") from None
    return conf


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

def run_reconstruction(scene: Scene, identities: dict[tuple[str, int], np.ndarray], work_dir: Path,
                       config: dict | None = None) -> Reconstruction:
    """Correspondences -> verified pairs -> database -> mapping -> refinement -> skeletons -> metric
    world frame (the module's docstring lists the steps and their results).

    work_dir receives database.db (and mapper scratch in work_dir/.work). Raises
    ``ReconstructionError`` when fewer than two cameras register.
    """
    conf = merge_conf(config)
    if not conf["fixed_cam_from_world"]:
        check_scene_feature_media(scene, conf["scene_features"])
    work_dir = Path(work_dir)
    lap = StepLaps()
    scene, _ = clean_tracklet_joints(scene, identities, conf["fix_2d_flips"], conf["smooth_2d_frames"],
                                     float(min_score_per_joint(conf["min_score"]).min()))
    corr = find_correspondences(scene, identities, conf)
    conf = {**conf, **corr.thresholds}
    lap("correspondences_s")
    pairs = verify_pairs(scene, corr, conf)
    lap("two_view_geometry_s")
    db = build_database(scene, corr, pairs, work_dir / "database.db", conf)
    lap("database_s")
    mapped = map_cameras(scene, corr, pairs, db, work_dir / ".work", conf)
    lap("mapping_s", children=mapped.runs)
    refined = mapping.refine_model(mapped.model, db.image_ids, db.image_keys, conf, constant_poses=mapped.fixed)
    lap("bundle_adjustment_s")
    final_adjustment(scene, corr, db, mapped, refined, conf)
    lap("final_bundle_adjustment_s")
    people = triangulate_people(scene, identities, mapped.model, db, refined.cam_from_world, conf)
    lap("triangulation_s")
    people = clean_people(people, refined.cam_from_world, conf)
    lap("skeleton_cleanup_s")
    world = metric_world_frame(mapped.model, db.image_ids, refined.cam_from_world, people.skeletons,
                               scene.camera_names, conf)
    lap("scale_s")
    trc = outputs.trc_settings(scene, conf["fps"], world.world_frame)
    report = outputs.report_of(scene, conf, corr, pairs, db, mapped, refined, people, world, trc, lap.timings)
    report["cpu_s"], report["peak_memory_mb"] = lap.cpu, lap.peak_mb
    return Reconstruction(model=mapped.model, cam_from_world=world.cam_from_world, skeletons=world.skeletons,
                          image_ids=db.image_ids, observations=corr.observations, world_frame=world.world_frame,
                          origin_camera=world.origin_camera, trc_fps=trc["fps"], report=report,
                          scene_rows=db.scene_rows)


# ----------------------------------------------------------------------------- the stage

def main(scene_dir, identities_path, out_dir, config: dict | None = None, scene: Scene | None = None) -> Path:
    """Reconstruct cameras and people into ``out_dir`` (each output appears complete, report.json
    last; other files there, e.g. the matching stage's, stay). Returns ``out_dir``.
    ``scene``: SCENE already read by ``load_scene`` (the pipeline reads it once for every stage)."""
    conf = merge_conf(config)
    t0 = time.perf_counter()
    child_process.prestart()  # the mapper's child process server loads while the scene is read
    # the features are the matching stage's
    scene = (scene.without_features() if scene is not None
             else load_scene(scene_dir, features=False, processes=num_processes(conf["processes"])))
    identities = read_identities(identities_path)
    check_camera_names(conf, scene)
    check_identities(Path(identities_path), identities, scene)
    reading = round(time.perf_counter() - t0, 3), peak_memory_mb()  # report.json "reading_s", peak "reading"
    out_dir = Path(out_dir)
    with staged_outputs(out_dir, overwrite=conf["overwrite"], inputs=[scene_dir, identities_path],
                        expected=["sparse", "skeletons.jsonl", "report.json"]) as tmp:
        res = run_reconstruction(scene, identities, tmp, conf)
        res.report["reading_s"] = reading[0]  # before the steps of "timings_s"
        res.report["peak_memory_mb"] = {"reading": reading[1], **res.report["peak_memory_mb"]}
        shutil.rmtree(tmp / ".work", ignore_errors=True)
        outputs.write_outputs(res, scene.cameras, tmp, text=conf["text"])
    logger.info("reconstruct: %d/%d cameras registered, %d points, reprojection %.2f px, scale x%.4g, "
                "%.1f s -> %s", len(res.report["cameras_registered"]), len(scene.camera_names),
                res.report["num_points3D"], res.report["mean_reprojection_error_px"],
                res.report["scale_factor"], time.perf_counter() - t0, out_dir)
    return out_dir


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


def options_from_flags(args) -> dict:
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
    return config


def cli(args) -> int:
    identities = args.identities or args.scene / "identities.jsonl"
    config = command_line_options(args, options_from_flags)
    try:
        out = main(args.scene, identities, args.output, config)
    except ReconstructionError as e:
        logger.error("reconstruct failed, nothing written: %s", e)
        return 1
    report = json.loads((out / "report.json").read_text())
    for cam, why in report["cameras_not_registered"].items():
        logger.warning("%s: not registered: %s", cam, why)
    return 0
