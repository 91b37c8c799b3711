"""The synth config: the code's defaults (``DEFAULT_CONFIG``), the preset files in ``scenes/`` and the checks.

The config is ``DEFAULT_CONFIG``, updated by a preset file ``scenes/<preset>.json``, updated by the caller's
overrides; unknown keys are errors, and every value is checked (type and range) before any work.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import pme_sfm
from pme_sfm.errors import InputError
from pme_sfm.options import check_options, is_number
from pme_sfm.synth import appearance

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
    """No key outside DEFAULT_CONFIG, and feature_weights' keys among appearance.DEFAULT_WEIGHTS."""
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
    _check_counts_and_intervals(cfg)
    _check_rates_and_scales(cfg)
    _check_lists_and_switches(cfg)
    cfg["feature_weights"] = {**appearance.DEFAULT_WEIGHTS, **cfg["feature_weights"]}
    if preset is not None:
        cfg["preset"] = preset
    return cfg


def _bad(cfg: dict, key: str, why: str):
    """Raise the InputError that names the option, its value and what is expected."""
    raise InputError(f"synth option {key!r} = {cfg[key]!r}: {why}")


def _check_counts_and_intervals(cfg: dict) -> None:
    """Whole-number counts (with their minimums) and the [min, max] pairs."""
    for key in ("num_cameras", "num_people", "num_frames", "seed", "feature_dim", "similar_pairs",
                "min_visible_joints"):
        if isinstance(cfg[key], bool) or not isinstance(cfg[key], int) or cfg[key] < 0:
            _bad(cfg, key, "expected a non-negative integer")
    for key, lo in (("num_cameras", 2), ("num_frames", 1), ("feature_dim", 8)):
        if cfg[key] < lo:
            _bad(cfg, key, f"must be at least {lo}")
    for key in ("area_size_m", "camera_distance_m", "camera_height_m", "stature_m", "walk_speed_mps",
                "outlier_px"):
        v = cfg[key]
        if (not isinstance(v, (list, tuple)) or len(v) != 2
                or not all(isinstance(x, (int, float)) and x >= 0 for x in v)):
            _bad(cfg, key, "expected two non-negative numbers")
        if key != "area_size_m" and v[0] > v[1]:
            _bad(cfg, key, "expected [min, max]")


def _check_rates_and_scales(cfg: dict) -> None:
    """Probabilities and fractions in [0, 1], the other numbers non-negative (fps, fov_coverage positive)."""
    for key in ("dropout_rate", "low_score_rate", "outlier_rate", "miss_rate", "occluded_drop_prob",
                "standing_fraction", "pause_prob", "meet_prob", "gesture_prob", "sign_flip_prob",
                "flip_quantile", "max_occluded_fraction", "track_correlation", "similar_cosine"):
        if not isinstance(cfg[key], (int, float)) or not 0 <= cfg[key] <= 1:
            _bad(cfg, key, "expected a number in [0, 1]")
    if cfg["dropout_rate"] + cfg["low_score_rate"] + cfg["outlier_rate"] > 1:
        _bad(cfg, "dropout_rate", "dropout_rate + low_score_rate + outlier_rate must not exceed 1")
    for key in ("fps", "noise_px", "spurious_rate", "fov_coverage", "focal_jitter", "max_k1",
                "personal_space_m", "min_separation_m", "min_height_px", "camera_yaw_jitter_deg",
                "camera_look_at_jitter_m", "camera_roll_deg", "camera_yaw_span_deg", "noise_size_exponent",
                "occlusion_mixing"):
        if not is_number(cfg[key]) or cfg[key] < 0:
            _bad(cfg, key, "expected a non-negative number")
    if cfg["fps"] <= 0 or cfg["fov_coverage"] <= 0:
        _bad(cfg, "fps" if cfg["fps"] <= 0 else "fov_coverage", "must be positive")
    if cfg["similar_pairs"] * 2 > cfg["num_people"]:
        _bad(cfg, "similar_pairs", f"at most num_people / 2 = {cfg['num_people'] // 2} pairs")


def _check_lists_and_switches(cfg: dict) -> None:
    """Image sizes, camera models, the true/false options and the feature weights' keys."""
    sizes = cfg["image_sizes"]
    if (not isinstance(sizes, list) or not sizes
            or not all(isinstance(s, (list, tuple)) and len(s) == 2 and all(isinstance(x, int) and x > 0
                                                                           for x in s) for s in sizes)):
        _bad(cfg, "image_sizes", "expected a list of [width, height] integer pairs")
    models = cfg["camera_models"]
    if not isinstance(models, list) or not models or set(models) - {"PINHOLE", "OPENCV", "SIMPLE_RADIAL"}:
        _bad(cfg, "camera_models", "expected a list drawn from PINHOLE, OPENCV, SIMPLE_RADIAL")
    for key in ("features", "background_images"):
        if not isinstance(cfg[key], bool):
            _bad(cfg, key, "expected true or false")
    fw = cfg["feature_weights"]
    if not isinstance(fw, dict) or set(fw) - set(appearance.DEFAULT_WEIGHTS):
        _bad(cfg, "feature_weights", f"expected an object with keys among {sorted(appearance.DEFAULT_WEIGHTS)}")
