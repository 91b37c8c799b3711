"""Stage `pme-sfm synth`: a synthetic scene folder with ground truth.

Static cameras around an area, people with anthropometric proportions walking, meeting and
gesturing, and what a 2D pose detector plus a re-ID network would report in each view
(occlusion, noise, dropouts, outliers, false detections, view-dependent appearance features).
The config is the code's defaults (``DEFAULT_CONFIG``), updated by a preset file
``scenes/<preset>.json``, updated by the caller's overrides; unknown keys are errors
(``pme_sfm.synth.config``). Everything random comes from one ``numpy.random.Generator`` seeded
with ``config["seed"]``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.options import parse_key_values
from pme_sfm.atomic import atomic_dir
from pme_sfm.scene import GroundTruth, PoseFrame
from pme_sfm.scene.cameras import write_cameras
from pme_sfm.scene.detections import write_pose_frames
from pme_sfm.scene.ground_truth import write_gt
from pme_sfm.synth import appearance, observe, people, pose_files, rig, timing
# the config lives in synth/config.py; DEFAULT_CONFIG and SCENES_DIR are offered here too, as before
from pme_sfm.synth.config import (DEFAULT_CONFIG, SCENES_DIR, list_presets, resolve_config,  # noqa: F401
                                  validate_config)

logger = logging.getLogger(__name__)

# Names of the observation flags in gt/info.json["stats"] (``<name>_fraction``).
_FLAG_NAMES = {observe.CLEAN: "clean", observe.OCCLUDED: "occluded_degraded",
               observe.OCCLUDED_DROPPED: "occluded_missing", observe.DROPOUT: "dropout",
               observe.LOW_SCORE: "low_score", observe.OUTLIER: "outlier",
               observe.SELF_HIDDEN: "face_hidden"}


# ----------------------------------------------------------------------------- generation

def generate_scene(config: dict):
    """Pure library function: config -> (cameras, poses, gt).

    cameras: {name: Camera}; poses: {camera: {frame: PoseFrame}} with people in random order;
    gt: GroundTruth (world->camera poses, COCO-17 joints in metres, identity of every pose entry,
    info with seed, lower-leg lengths, scene and area size, measured observation rates).
    """
    poses: dict[str, dict[int, PoseFrame]] = {}
    cameras, gt = stream_scene(config, lambda name, frames: poses.setdefault(name, {}).update(frames))
    return cameras, poses, gt


def stream_scene(config: dict, emit, frames_per_chunk: int | None = None):
    """``generate_scene`` that hands the pose frames to ``emit(camera, {frame: PoseFrame})`` camera by
    camera, a chunk of frames at a time (default ``pose_files.chunk_frames``), instead of holding them all:
    a chunk's re-ID features are in memory, not the recording's. Returns (cameras, gt); the same scene for
    any chunk size."""
    cfg = validate_config(config)
    streams = _random_streams(cfg["seed"])
    names = _camera_names(cfg["num_cameras"])
    cameras, cam_from_world = _make_rig(cfg, names, streams.rig)
    cast = _simulate_people(cfg, names, streams.people)
    model = _appearance_model(cfg, names, cast.views, streams.appearance)
    frames_per_chunk = frames_per_chunk or pose_files.chunk_frames(cfg["num_people"])

    identities: dict[tuple[str, int], np.ndarray] = {}
    tally = np.zeros(8, int)
    n_spurious = 0
    for name in names:
        det, flag_counts = _observe_view(cfg, name, cameras[name], cam_from_world[name], cast.views[name],
                                         model, streams.observations)
        tally += flag_counts
        n_spurious += len(det.spurious)
        for frames, ids in pose_files.pose_chunks(det, model, cast.joints.shape[2], streams.order,
                                                  frames_per_chunk):
            emit(name, frames)
            identities.update({(name, f): v for f, v in ids.items()})

    stats = _observation_stats(cfg, tally, identities, n_spurious)
    gt = _ground_truth(cfg, cam_from_world, cast, identities, stats)
    if cast.clocks:
        gt.info["time"] = timing.gt_time_info(cast.clocks, names[0])
    if cfg["background_images"]:
        gt.info["background"] = _background_info(cfg["seed"])
    return cameras, gt


@dataclass
class _Streams:
    """Independent random streams, so switching features off does not change the keypoints."""

    rig: np.random.Generator
    people: np.random.Generator
    observations: np.random.Generator
    appearance: np.random.Generator
    order: np.random.Generator       # the order of the people in each pose file


def _random_streams(seed: int) -> _Streams:
    """Five generators spawned from ``seed`` (the same seed, the same scene)."""
    seq = np.random.SeedSequence(seed)
    return _Streams(*(np.random.default_rng(s) for s in seq.spawn(5)))


def _camera_names(num_cameras: int) -> list[str]:
    """cam0, cam1, ... zero-padded to the widest index (cam00..cam11 for 12 cameras)."""
    width = len(str(num_cameras - 1))
    return [f"cam{i:0{width}d}" for i in range(num_cameras)]


def _make_rig(cfg: dict, names: list[str], rng: np.random.Generator):
    """({camera: Camera}, {camera: (R, t) cam_from_world}) placed around the area as the config says."""
    return rig.make_rig(
        cfg["num_cameras"], cfg["area_size_m"], rng, distance_m=cfg["camera_distance_m"],
        height_m=cfg["camera_height_m"], yaw_span_deg=cfg["camera_yaw_span_deg"],
        yaw_jitter_deg=cfg["camera_yaw_jitter_deg"], look_at_jitter_m=cfg["camera_look_at_jitter_m"],
        roll_deg=cfg["camera_roll_deg"], image_sizes=cfg["image_sizes"], camera_models=cfg["camera_models"],
        fov_coverage=cfg["fov_coverage"], focal_jitter=cfg["focal_jitter"], max_k1=cfg["max_k1"], names=names)


@dataclass
class _Cast:
    """The people of the scene: bodies, GT joints and what each camera's clock sees of them."""

    bodies: list[people.Body]
    joints: np.ndarray                      # [F x P x 17 x 3] world metres, the reference camera's frames 0..F-1
    views: dict[str, timing.CameraView]     # what each camera sees at its own frames
    clocks: dict[str, timing.CameraClock] | None   # None: the cameras are synchronised


def _simulate_people(cfg: dict, names: list[str], rng: np.random.Generator) -> _Cast:
    """Bodies and motion over the world frames every camera needs, then each camera's view of them."""
    P, F = cfg["num_people"], cfg["num_frames"]
    bodies = people.sample_bodies(P, cfg["stature_m"], rng)
    clocks = timing.camera_clocks(cfg, names)
    world_first, world_count = timing.world_frames(clocks, cfg["fps"], F) if clocks else (0, F)
    motion = people.simulate_motion(
        P, world_count, cfg["fps"], cfg["area_size_m"], rng, bodies, walk_speed_mps=cfg["walk_speed_mps"],
        standing_fraction=cfg["standing_fraction"], pause_prob=cfg["pause_prob"], meet_prob=cfg["meet_prob"],
        personal_space_m=cfg["personal_space_m"], min_separation_m=cfg["min_separation_m"],
        gesture_prob=cfg["gesture_prob"])
    joints = people.pose_joints(motion, bodies)                        # [F x P x 17 x 3]
    statures = np.array([b.stature_m for b in bodies])
    capsules = people.body_capsules(joints, statures)
    views = timing.camera_views(clocks, names, joints, motion, statures, world_first, cfg["fps"], capsules)
    if clocks:
        joints = joints[-world_first:-world_first + F]   # GT: world frames 0..F-1 (the reference's)
    return _Cast(bodies=bodies, joints=joints, views=views, clocks=clocks)


def _appearance_model(cfg: dict, names: list[str], views: dict, rng: np.random.Generator):
    """The re-ID-like feature model (appearance.AppearanceModel), or None without features."""
    if not cfg["features"]:
        return None
    pairs = [(2 * i, 2 * i + 1) for i in range(cfg["similar_pairs"])]
    return appearance.AppearanceModel(
        cfg["num_people"], names, max(v.num_frames for v in views.values()), rng, dim=cfg["feature_dim"],
        weights=cfg["feature_weights"], similar_pairs=pairs, similar_cosine=cfg["similar_cosine"],
        track_correlation=cfg["track_correlation"], sign_flip_prob=cfg["sign_flip_prob"],
        flip_quantile=cfg["flip_quantile"], occlusion_mixing=cfg["occlusion_mixing"],
        view_harmonics=cfg["view_harmonics"])


def _observe_view(cfg: dict, name: str, camera, cam_from_world, view, model, rng: np.random.Generator):
    """What the detector reports in one camera: (pose_files.CameraDetections with the features' draws
    reserved, the detected people's joint flag counts [8])."""
    R, t = cam_from_world
    obs = observe.observe_camera(
        camera, R, t, view.joints, view.heading_rad, view.head_yaw_rad, view.capsules, rng,
        noise_px=cfg["noise_px"], noise_size_exponent=cfg["noise_size_exponent"],
        occluded_drop_prob=cfg["occluded_drop_prob"], dropout_rate=cfg["dropout_rate"],
        low_score_rate=cfg["low_score_rate"], outlier_rate=cfg["outlier_rate"],
        outlier_px=cfg["outlier_px"], min_visible_joints=cfg["min_visible_joints"],
        min_height_px=cfg["min_height_px"], miss_rate=cfg["miss_rate"],
        max_occluded_fraction=cfg["max_occluded_fraction"])
    flag_counts = np.bincount(obs.flags[obs.detected].ravel(), minlength=8)[:8]
    spurious = observe.spurious_detections(obs, camera, cfg["spurious_rate"], rng, noise_px=cfg["noise_px"])
    det = pose_files.CameraDetections(name, obs, view, spurious)
    pose_files.reserve_features(det, model)
    return det, flag_counts


def _observation_stats(cfg: dict, tally: np.ndarray, identities: dict, n_spurious: int) -> dict:
    """The measured observation rates of gt/info.json["stats"]: joint flag fractions, person views, false
    detections."""
    C, P, F = cfg["num_cameras"], cfg["num_people"], cfg["num_frames"]
    n_joint_obs = max(int(tally.sum()), 1)
    n_person_views = sum(int((ids >= 0).sum()) for ids in identities.values())
    stats = {f"{n}_fraction": round(float(tally[k]) / n_joint_obs, 5) for k, n in _FLAG_NAMES.items()}
    stats.update({"person_views": n_person_views,
                  "person_view_fraction": round(n_person_views / (C * P * F), 4),
                  "spurious_detections": n_spurious,
                  "spurious_per_camera_frame": round(n_spurious / (C * F), 5)})
    return stats


def _ground_truth(cfg: dict, cam_from_world: dict, cast: _Cast, identities: dict, stats: dict) -> GroundTruth:
    """GroundTruth of the scene: camera poses, 3D joints per frame and person, identities and gt/info.json."""
    P, F = cfg["num_people"], cfg["num_frames"]
    return GroundTruth(
        cam_from_world={n: (np.asarray(R), np.asarray(t)) for n, (R, t) in cam_from_world.items()},
        joints3d={f: {p: cast.joints[f, p] for p in range(P)} for f in range(F)},
        identities=identities,
        info={"preset": cfg.get("preset"), "seed": cfg["seed"], "num_people": P, "num_frames": F,
              "fps": cfg["fps"], "world": "z up, floor z = 0, metres",
              "lower_leg_m": {str(p): round(b.lower_leg_m, 5) for p, b in enumerate(cast.bodies)},
              "stature_m": {str(p): round(b.stature_m, 5) for p, b in enumerate(cast.bodies)},
              "similar_appearance_pairs": [[2 * i, 2 * i + 1] for i in range(cfg["similar_pairs"])],
              "scene_size_m": round(rig.scene_size_m(cam_from_world), 5),
              "area_size_m": list(cfg["area_size_m"]),
              "stats": stats,
              "config": {k: v for k, v in cfg.items() if k != "preset"}})


def _background_info(seed: int) -> dict:
    """gt/info.json["background"]: the seed and planes that write_background_images renders."""
    from dataclasses import asdict

    from pme_sfm.synth.render import default_planes

    return {"seed": seed, "images": "images/<camera>/000000.png",
            "planes": [asdict(p) for p in default_planes()]}


def write_background_images(scene_dir: Path, cameras, gt: GroundTruth) -> Path:
    """Render the textured planes of ``gt.info["background"]`` for every camera into SCENE/images/."""
    import cv2

    from pme_sfm.atomic import atomic_dir
    from pme_sfm.synth.render import Plane, render_background

    bg = gt.info["background"]
    planes = [Plane(**{k: tuple(v) if isinstance(v, list) else v for k, v in p.items()}) for p in bg["planes"]]
    with atomic_dir(Path(scene_dir) / "images") as tmp:
        for name, cam in cameras.items():
            img = render_background(cam, *gt.cam_from_world[name], planes=planes, seed=int(bg["seed"]))
            (tmp / name).mkdir()
            if not cv2.imwrite(str(tmp / name / "000000.png"), img):
                raise OSError(f"{tmp / name / '000000.png'}: cannot write the image")
    return Path(scene_dir) / "images"


def main(out_dir: str | Path, preset: str = "default", overrides: dict | None = None,
         overwrite: bool = True) -> Path:
    """Write a synthetic scene folder (cameras.json, poses/, gt/) at ``out_dir`` atomically."""
    cfg = resolve_config(preset, overrides)
    t0 = time.perf_counter()
    out = Path(out_dir)
    with atomic_dir(out, overwrite=overwrite) as tmp:   # the pose files are written as they are made
        cameras, gt = stream_scene(cfg, lambda name, frames: write_pose_frames(tmp / "poses" / name, frames))
        write_cameras(tmp / "cameras.json", cameras)
        write_gt(tmp / "gt", gt)
    if "time" in gt.info:
        timing.write_camera_fps(out / "cameras.json", gt.info["time"]["fps"])
    if cfg["background_images"]:
        write_background_images(out, cameras, gt)
    s = gt.info["stats"]
    logger.info("synth %s: %d cameras, %d people, %d frames, %d person views (%.0f%%), %d spurious, "
                "occluded joints %.1f%%; generated and written in %.1f s -> %s",
                cfg["preset"], len(cameras), cfg["num_people"], cfg["num_frames"], s["person_views"],
                100 * s["person_view_fraction"], s["spurious_detections"],
                100 * (s["occluded_degraded_fraction"] + s["occluded_missing_fraction"]),
                time.perf_counter() - t0, out)
    return out


# ----------------------------------------------------------------------------- CLI

def add_arguments(parser) -> None:
    """The `pme-sfm synth` flags."""
    parser.add_argument("out", nargs="?", help="scene folder to write")
    parser.add_argument("--preset", default="default",
                        help="preset name in scenes/ (see --list-presets) or a JSON file of options")
    parser.add_argument("--cameras", type=int, help="number of cameras")
    parser.add_argument("--people", type=int, help="number of people")
    parser.add_argument("--frames", type=int, help="number of frames")
    parser.add_argument("--seed", type=int, help="random seed (same seed, same scene)")
    parser.add_argument("--noise-px", type=float, help="2D joint noise sigma in pixels")
    parser.add_argument("--spurious-rate", type=float, help="false detections per camera and frame")
    parser.add_argument("--no-features", action="store_true", help="no appearance features in the pose files")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any other option of the preset files (VALUE is JSON), repeatable")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    parser.add_argument("--list-presets", action="store_true", help="list the presets and exit")


def cli(args) -> int:
    """`pme-sfm synth`: list the presets, or write the scene with the flags as overrides."""
    if args.list_presets:
        for name, desc in list_presets().items():
            print(f"{name:12s} {desc}")  # the listing is the command's output, not a log line
        return 0
    if not args.out:
        raise InputError("synth: the output folder OUT is required (or use --list-presets)")
    overrides = parse_key_values(args.set, "--set")
    for key, value in (("num_cameras", args.cameras), ("num_people", args.people),
                       ("num_frames", args.frames), ("seed", args.seed), ("noise_px", args.noise_px),
                       ("spurious_rate", args.spurious_rate)):
        if value is not None:
            overrides[key] = value
    if args.no_features:
        overrides["features"] = False
    main(args.out, preset=args.preset, overrides=overrides, overwrite=args.overwrite)
    return 0
