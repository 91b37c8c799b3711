"""Stage `pme-sfm synth`: a synthetic scene folder with ground truth.

Static cameras around an area, people with anthropometric proportions walking, meeting and
gesturing, and what a 2D pose detector plus a re-ID network would report in each view
(occlusion, noise, dropouts, outliers, false detections, view-dependent appearance features).
The config is the code's defaults (``DEFAULT_CONFIG``), updated by a preset file
``scenes/<preset>.json``, updated by the caller's overrides; unknown keys are errors.
Everything random comes from one ``numpy.random.Generator`` seeded with ``config["seed"]``.
"""
from __future__ import annotations

import copy
import json
import logging
import time
from pathlib import Path

import numpy as np

import pme_sfm
from pme_sfm.errors import InputError
from pme_sfm.options import check_options, is_number, parse_key_values
from pme_sfm.scene import GroundTruth, PoseFrame, write_scene
from pme_sfm.synth import appearance, observe, people, rig, timing

logger = logging.getLogger(__name__)

SCENES_DIR = Path(pme_sfm.__file__).resolve().parents[1] / "scenes"

DEFAULT_CONFIG = {
    "description": "",
    "seed": 0,
    "num_cameras": 5,
    "num_people": 3,
    "num_frames": 200,
    "fps": 25.0,
    # --- area and cameras
    "area_size_m": [6.0, 6.0],          # walkable rectangle (x, y) centred on the world origin
    "camera_distance_m": [4.5, 8.0],    # horizontal distance of the cameras from the area centre
    "camera_height_m": [1.0, 3.5],
    "camera_yaw_span_deg": 360.0,       # cameras evenly spread in yaw over this arc (360 = all around)
    "camera_yaw_jitter_deg": 25.0,      # ... plus this jitter
    "camera_look_at_jitter_m": 0.8,     # look-at point: area centre +- this, at 0.8-1.2 m height
    "camera_roll_deg": 2.0,
    "image_sizes": [[1920, 1080], [1280, 720], [1600, 1200]],
    "camera_models": ["PINHOLE", "OPENCV"],
    "fov_coverage": 1.0,                # image width spans this x the area half-diagonal (<1: partial views)
    "focal_jitter": 0.2,
    "max_k1": 0.06,                     # radial distortion of OPENCV cameras, |k1| <= this
    # --- people
    "stature_m": [1.55, 1.95],
    "walk_speed_mps": [0.7, 1.4],
    "standing_fraction": 0.25,          # share of people who stand and gesture instead of walking
    "pause_prob": 0.3,                  # chance a walker stops (and turns to someone) at a waypoint
    "meet_prob": 0.3,                   # chance a walker's next waypoint is next to another person
    "personal_space_m": 0.6,
    "min_separation_m": 0.4,            # pelvis-to-pelvis, never closer
    "gesture_prob": 0.6,
    # --- 2D detections
    "noise_px": 2.5,                    # joint noise sigma for a 400 px tall person (RMS over joints)
    "noise_size_exponent": 0.5,         # sigma grows with (person height / 400 px) ** this
    "occluded_drop_prob": 0.6,          # a joint hidden by another person: missing, else degraded
    "max_occluded_fraction": 0.75,      # people hidden more than this are not detected
    "dropout_rate": 0.03,               # per visible joint: score 0
    "low_score_rate": 0.05,             # per visible joint: score 0.05-0.3 and twice the noise
    "outlier_rate": 0.005,              # per visible joint: displaced by outlier_px
    "outlier_px": [20.0, 80.0],
    "spurious_rate": 0.05,              # false detections (fragments, ghosts) per camera and frame
    "miss_rate": 0.02,                  # per person and view: the detector misses a visible person
    "min_visible_joints": 6,
    "min_height_px": 40.0,
    # --- appearance features (re-ID-like)
    "features": True,
    "feature_dim": 256,
    "feature_weights": dict(appearance.DEFAULT_WEIGHTS),
    "similar_pairs": 0,                 # pairs of people dressed alike
    "similar_cosine": 0.7,
    "view_harmonics": [1.0, 0.55],
    "track_correlation": 0.9,           # frame-to-frame correlation of the slow feature noise
    "sign_flip_prob": 0.4,
    "flip_quantile": 0.5,               # elements below this quantile of |x| may flip sign
    "occlusion_mixing": 0.8,
    # --- media: a rendered textured background (floor + walls, pme_sfm.synth.render), no people drawn
    "background_images": False,         # write SCENE/images/<camera>/000000.png; planes in gt/info.json
    # --- unsynchronised cameras (pme_sfm.synth.timing): camera c's frame f is world time f / fps_c + offset_c
    "camera_time_offsets_s": None,      # per camera (list, {camera: s} or one number); the first camera is 0
    "camera_fps": None,                 # per camera frame rates (same forms); None = all at fps
}


# ----------------------------------------------------------------------------- config

def list_presets() -> dict[str, str]:
    """{preset name: description} of the preset files in ``scenes/``."""
    out = {}
    for path in sorted(SCENES_DIR.glob("*.json")):
        try:
            out[path.stem] = json.loads(path.read_text()).get("description", "")
        except (json.JSONDecodeError, AttributeError):
            out[path.stem] = "(unreadable)"
    return out


def _check_keys(cfg: dict, source: str) -> None:
    check_options(cfg, DEFAULT_CONFIG, f"{source}: synth")
    if "feature_weights" in cfg:
        fw = cfg["feature_weights"]
        if not isinstance(fw, dict) or set(fw) - set(appearance.DEFAULT_WEIGHTS):
            raise InputError(f"{source}: feature_weights must be an object with keys among "
                             f"{sorted(appearance.DEFAULT_WEIGHTS)}, got {fw!r}")


def resolve_config(preset: str | Path = "default", overrides: dict | None = None) -> dict:
    """Defaults, updated by the preset (a name in ``scenes/`` or a JSON path), updated by overrides."""
    path = Path(preset)
    if path.suffix != ".json":
        path = SCENES_DIR / f"{preset}.json"
    if not path.is_file():
        raise InputError(f"{path}: no such preset; presets: {sorted(list_presets())}")
    try:
        preset_cfg = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: malformed JSON ({e})") from None
    if not isinstance(preset_cfg, dict):
        raise InputError(f"{path}: expected a JSON object of synth options")
    _check_keys(preset_cfg, str(path))
    overrides = dict(overrides or {})
    _check_keys(overrides, "overrides")
    cfg = copy.deepcopy(DEFAULT_CONFIG)
    for layer in (preset_cfg, overrides):
        for k, v in layer.items():
            cfg[k] = {**cfg[k], **v} if k == "feature_weights" else v
    cfg["preset"] = path.stem
    return validate_config(cfg)


def validate_config(cfg: dict) -> dict:
    """Type and range checks; raises InputError naming the option."""
    cfg = dict(cfg)
    preset = cfg.pop("preset", None)
    _check_keys(cfg, "config")
    cfg = {**copy.deepcopy(DEFAULT_CONFIG), **cfg}

    def bad(key, why):
        raise InputError(f"synth option {key!r} = {cfg[key]!r}: {why}")

    for key in ("num_cameras", "num_people", "num_frames", "seed", "feature_dim", "similar_pairs",
                "min_visible_joints"):
        if isinstance(cfg[key], bool) or not isinstance(cfg[key], int) or cfg[key] < 0:
            bad(key, "expected a non-negative integer")
    for key, lo in (("num_cameras", 2), ("num_frames", 1), ("feature_dim", 8)):
        if cfg[key] < lo:
            bad(key, f"must be at least {lo}")
    for key in ("area_size_m", "camera_distance_m", "camera_height_m", "stature_m", "walk_speed_mps",
                "outlier_px"):
        v = cfg[key]
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or not all(isinstance(x, (int, float)) and x >= 0 for x in v)):
            bad(key, "expected two non-negative numbers")
        if key != "area_size_m" and v[0] > v[1]:
            bad(key, "expected [min, max]")
    for key in ("dropout_rate", "low_score_rate", "outlier_rate", "miss_rate", "occluded_drop_prob",
                "standing_fraction", "pause_prob", "meet_prob", "gesture_prob", "sign_flip_prob",
                "flip_quantile", "max_occluded_fraction", "track_correlation", "similar_cosine"):
        if not isinstance(cfg[key], (int, float)) or not 0 <= cfg[key] <= 1:
            bad(key, "expected a number in [0, 1]")
    if cfg["dropout_rate"] + cfg["low_score_rate"] + cfg["outlier_rate"] > 1:
        bad("dropout_rate", "dropout_rate + low_score_rate + outlier_rate must not exceed 1")
    for key in ("fps", "noise_px", "spurious_rate", "fov_coverage", "focal_jitter", "max_k1",
                "personal_space_m", "min_separation_m", "min_height_px", "camera_yaw_jitter_deg",
                "camera_look_at_jitter_m", "camera_roll_deg", "camera_yaw_span_deg", "noise_size_exponent",
                "occlusion_mixing"):
        if not is_number(cfg[key]) or cfg[key] < 0:
            bad(key, "expected a non-negative number")
    if cfg["fps"] <= 0 or cfg["fov_coverage"] <= 0:
        bad("fps" if cfg["fps"] <= 0 else "fov_coverage", "must be positive")
    if cfg["similar_pairs"] * 2 > cfg["num_people"]:
        bad("similar_pairs", f"at most num_people / 2 = {cfg['num_people'] // 2} pairs")
    sizes = cfg["image_sizes"]
    if (not isinstance(sizes, list) or not sizes
            or not all(isinstance(s, (list, tuple)) and len(s) == 2 and all(isinstance(x, int) and x > 0
                                                                           for x in s) for s in sizes)):
        bad("image_sizes", "expected a list of [width, height] integer pairs")
    models = cfg["camera_models"]
    if not isinstance(models, list) or not models or set(models) - {"PINHOLE", "OPENCV", "SIMPLE_RADIAL"}:
        bad("camera_models", "expected a list drawn from PINHOLE, OPENCV, SIMPLE_RADIAL")
    for key in ("features", "background_images"):
        if not isinstance(cfg[key], bool):
            bad(key, "expected true or false")
    fw = cfg["feature_weights"]
    if not isinstance(fw, dict) or set(fw) - set(appearance.DEFAULT_WEIGHTS):
        bad("feature_weights", f"expected an object with keys among {sorted(appearance.DEFAULT_WEIGHTS)}")
    cfg["feature_weights"] = {**appearance.DEFAULT_WEIGHTS, **cfg["feature_weights"]}
    if preset is not None:
        cfg["preset"] = preset
    return cfg


# ----------------------------------------------------------------------------- generation

def generate_scene(config: dict):
    """Pure library function: config -> (cameras, poses, gt).

    cameras: {name: Camera}; poses: {camera: {frame: PoseFrame}} with people in random order;
    gt: GroundTruth (world->camera poses, COCO-17 joints in metres, identity of every pose entry,
    info with seed, lower-leg lengths, scene and area size, measured observation rates).
    """
    cfg = validate_config(config)
    seq = np.random.SeedSequence(cfg["seed"])
    # independent streams, so switching features off does not change the keypoints
    rng_rig, rng_people, rng_obs, rng_app, rng_order = (np.random.default_rng(s) for s in seq.spawn(5))
    C, P, F = cfg["num_cameras"], cfg["num_people"], cfg["num_frames"]
    width = len(str(C - 1))
    names = [f"cam{i:0{width}d}" for i in range(C)]
    cameras, cam_from_world = rig.make_rig(
        C, cfg["area_size_m"], rng_rig, distance_m=cfg["camera_distance_m"], height_m=cfg["camera_height_m"],
        yaw_span_deg=cfg["camera_yaw_span_deg"], yaw_jitter_deg=cfg["camera_yaw_jitter_deg"],
        look_at_jitter_m=cfg["camera_look_at_jitter_m"],
        roll_deg=cfg["camera_roll_deg"], image_sizes=cfg["image_sizes"], camera_models=cfg["camera_models"],
        fov_coverage=cfg["fov_coverage"], focal_jitter=cfg["focal_jitter"], max_k1=cfg["max_k1"], names=names)

    bodies = people.sample_bodies(P, cfg["stature_m"], rng_people)
    clocks = timing.camera_clocks(cfg, names)
    world_first, world_count = timing.world_frames(clocks, cfg["fps"], F) if clocks else (0, F)
    motion = people.simulate_motion(
        P, world_count, cfg["fps"], cfg["area_size_m"], rng_people, bodies, walk_speed_mps=cfg["walk_speed_mps"],
        standing_fraction=cfg["standing_fraction"], pause_prob=cfg["pause_prob"], meet_prob=cfg["meet_prob"],
        personal_space_m=cfg["personal_space_m"], min_separation_m=cfg["min_separation_m"],
        gesture_prob=cfg["gesture_prob"])
    joints = people.pose_joints(motion, bodies)                        # [F x P x 17 x 3]
    statures = np.array([b.stature_m for b in bodies])
    capsules = people.body_capsules(joints, statures)
    views = timing.camera_views(clocks, names, joints, motion, statures, world_first, cfg["fps"], capsules)
    if clocks:
        joints = joints[-world_first:-world_first + F]   # GT: world frames 0..F-1 (the reference's)

    model = None
    if cfg["features"]:
        pairs = [(2 * i, 2 * i + 1) for i in range(cfg["similar_pairs"])]
        model = appearance.AppearanceModel(
            P, names, max(v.num_frames for v in views.values()), rng_app, dim=cfg["feature_dim"], weights=cfg["feature_weights"], similar_pairs=pairs,
            similar_cosine=cfg["similar_cosine"], track_correlation=cfg["track_correlation"],
            sign_flip_prob=cfg["sign_flip_prob"], flip_quantile=cfg["flip_quantile"],
            occlusion_mixing=cfg["occlusion_mixing"], view_harmonics=cfg["view_harmonics"])

    poses: dict[str, dict[int, PoseFrame]] = {}
    identities: dict[tuple[str, int], np.ndarray] = {}
    tally = np.zeros(8, int)
    n_spurious = 0
    for name in names:
        R, t = cam_from_world[name]
        view = views[name]
        obs = observe.observe_camera(
            cameras[name], R, t, view.joints, view.heading_rad, view.head_yaw_rad, view.capsules, rng_obs,
            noise_px=cfg["noise_px"], noise_size_exponent=cfg["noise_size_exponent"],
            occluded_drop_prob=cfg["occluded_drop_prob"], dropout_rate=cfg["dropout_rate"],
            low_score_rate=cfg["low_score_rate"], outlier_rate=cfg["outlier_rate"],
            outlier_px=cfg["outlier_px"], min_visible_joints=cfg["min_visible_joints"],
            min_height_px=cfg["min_height_px"], miss_rate=cfg["miss_rate"],
            max_occluded_fraction=cfg["max_occluded_fraction"])
        tally += np.bincount(obs.flags[obs.detected].ravel(), minlength=8)[:8]
        spurious = observe.spurious_detections(obs, cameras[name], cfg["spurious_rate"], rng_obs,
                                               noise_px=cfg["noise_px"])
        n_spurious += len(spurious)
        ff, pp = np.nonzero(obs.detected)
        feats = None
        if model is not None:
            q = obs.occluder[ff, pp]
            feats = model.features(name, ff, pp, obs.view_angle_rad[ff, pp], view.gait_phase_rad[ff, pp],
                                   obs.occluded_fraction[ff, pp], q,
                                   obs.view_angle_rad[ff, np.where(q >= 0, q, 0)])
        per_frame: dict[int, list] = {f: [] for f in range(view.num_frames)}
        for i, (f, p) in enumerate(zip(ff, pp)):
            per_frame[f].append((obs.keypoints[f, p], int(p), None if feats is None else feats[i]))
        if spurious:
            sf, skp, sparent = zip(*spurious)
            sparent = np.array(sparent)
            sfeats = None
            if model is not None:
                parent_feats = np.zeros((len(sparent), cfg["feature_dim"]))
                for k, (f, par) in enumerate(zip(sf, sparent)):
                    match = [e[2] for e in per_frame[f] if e[1] == par]
                    if match:
                        parent_feats[k] = match[0]
                    else:
                        sparent[k] = -1
                sfeats = model.spurious_features(name, sparent, parent_feats)
            for k, (f, kp) in enumerate(zip(sf, skp)):
                per_frame[f].append((kp, -1, None if sfeats is None else sfeats[k]))
        poses[name] = {}
        for f, entries in per_frame.items():
            order = rng_order.permutation(len(entries))  # file order carries no identity
            entries = [entries[i] for i in order]
            kps = (np.stack([e[0] for e in entries]) if entries
                   else np.zeros((0, joints.shape[2], 3)))
            fe = (np.stack([e[2] for e in entries]) if (entries and model is not None) else None)
            poses[name][f] = PoseFrame(keypoints=kps, features=fe)
            identities[(name, f)] = np.array([e[1] for e in entries], int)

    n_joint_obs = max(int(tally.sum()), 1)
    n_person_views = sum(int((ids >= 0).sum()) for ids in identities.values())
    flag_names = {observe.CLEAN: "clean", observe.OCCLUDED: "occluded_degraded",
                  observe.OCCLUDED_DROPPED: "occluded_missing", observe.DROPOUT: "dropout",
                  observe.LOW_SCORE: "low_score", observe.OUTLIER: "outlier",
                  observe.SELF_HIDDEN: "face_hidden"}
    stats = {f"{n}_fraction": round(float(tally[k]) / n_joint_obs, 5) for k, n in flag_names.items()}
    stats.update({"person_views": n_person_views,
                  "person_view_fraction": round(n_person_views / (C * P * F), 4),
                  "spurious_detections": n_spurious,
                  "spurious_per_camera_frame": round(n_spurious / (C * F), 5)})
    gt = GroundTruth(
        cam_from_world={n: (np.asarray(R), np.asarray(t)) for n, (R, t) in cam_from_world.items()},
        joints3d={f: {p: joints[f, p] for p in range(P)} for f in range(F)},
        identities=identities,
        info={"preset": cfg.get("preset"), "seed": cfg["seed"], "num_people": P, "num_frames": F,
              "fps": cfg["fps"], "world": "z up, floor z = 0, metres",
              "lower_leg_m": {str(p): round(b.lower_leg_m, 5) for p, b in enumerate(bodies)},
              "stature_m": {str(p): round(b.stature_m, 5) for p, b in enumerate(bodies)},
              "similar_appearance_pairs": [[2 * i, 2 * i + 1] for i in range(cfg["similar_pairs"])],
              "scene_size_m": round(rig.scene_size_m(cam_from_world), 5),
              "area_size_m": list(cfg["area_size_m"]),
              "stats": stats,
              "config": {k: v for k, v in cfg.items() if k != "preset"}})
    if clocks:
        gt.info["time"] = timing.gt_time_info(clocks, names[0])
    if cfg["background_images"]:
        from dataclasses import asdict

        from pme_sfm.synth.render import default_planes

        gt.info["background"] = {"seed": cfg["seed"], "images": "images/<camera>/000000.png",
                                 "planes": [asdict(p) for p in default_planes()]}
    return cameras, poses, gt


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
    cameras, poses, gt = generate_scene(cfg)
    t1 = time.perf_counter()
    out = write_scene(out_dir, cameras, poses, gt, overwrite=overwrite)
    if "time" in gt.info:
        timing.write_camera_fps(out / "cameras.json", gt.info["time"]["fps"])
    if cfg["background_images"]:
        write_background_images(out, cameras, gt)
    s = gt.info["stats"]
    logger.info("synth %s: %d cameras, %d people, %d frames, %d person views (%.0f%%), %d spurious, "
                "occluded joints %.1f%%; generated in %.1f s, written in %.1f s -> %s",
                cfg["preset"], len(cameras), cfg["num_people"], cfg["num_frames"], s["person_views"],
                100 * s["person_view_fraction"], s["spurious_detections"],
                100 * (s["occluded_degraded_fraction"] + s["occluded_missing_fraction"]),
                t1 - t0, time.perf_counter() - t1, out)
    return out


# ----------------------------------------------------------------------------- CLI

def add_arguments(parser) -> None:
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
