"""Unknown or approximate intrinsics: `pme-sfm run --intrinsics known|refine|unknown`.

- ``known`` (default): cameras.json's intrinsics, fixed (today's behaviour).
- ``refine``: cameras.json's intrinsics are the start; pycolmap's bundle adjustment refines the focal
  length (``refine_principal_point`` / ``refine_extra_params`` also, when asked) during mapping.
- ``unknown``: cameras.json gives only model, width and height (``pme-sfm init`` writes such files);
  the focal length starts at ``focal_prior`` x max(width, height) (COLMAP's own prior), the principal
  point at the image centre, distortion 0, and the bundle adjustment refines the focal length.
  ``unknown`` with params in cameras.json is an error (use ``refine``).

How (two passes, nothing hand-optimised): pass 1 reconstructs with the mapper's BA refining the
focal length (``ba_refine_focal_length``, ``abs_pose_refine_focal_length``: pycolmap's options) into
OUT/intrinsics/pass1. Unknown mode then gives each camera one focal length for x and y
(``square_pixels``, ``square_pixel_model``: pycolmap's BA re-adjusts it; pass 1's fy came out
1.4-4.4% short on synthetic scenes, fx within 2%: level cameras let all fy drift together as a
vertical stretch of the people, which reprojection hardly sees; real pixels are square to 0.3%).
Reprojection pins the focal lengths' ratios well but, on real detections, not
their common scale (2D joints carry view-dependent biases; on the Pose2Sim videos pass 1 ends 9-18%
long): so all pass-1 focals are then rescaled together by the factor that makes
the people's bones most rigid (``rigidity_scale``: a wrong focal length distorts the reconstruction
in depth, so bones change length as people move; pycolmap's BA re-adjusts poses and points at each
trial factor). The final reconstruction runs with that estimate as known intrinsics
(OUT/intrinsics/calibrated: the scene with the estimated cameras.json), so the exported cameras.toml,
rig.json, the COLMAP model and the skeletons all carry it. The principal point stays at the image
centre: people do not pin it (synthetic scene: each camera's alone is known to 1.4-7.0 px, but the
weakest combinations of all of them to 56-180 px, worse than the centre; freeing it in pycolmap's
BA moves it 16-503 px away; tools/eval_principal_point.py).
Sensitivity: on the pass-1 model the focal length of each camera in turn, and all of them together,
are held at +-``probe_rel`` and everything else re-adjusted; the rise of the squared reprojection
errors gives the focal's standard error. Warnings name the cameras where it exceeds
``max_focal_std_rel``, and say when reprojection and rigidity disagree by more than that.

Outputs: report.json ``intrinsics``: mode, per camera the initial and estimated params, the focal
change (relative), the sensitivity (px of mean reprojection error per probe); ``focal_std_rel_common``
(all focals together); ``rigidity`` (the factor, the curve [[factor, bone length variation, cost]]).
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from pme_sfm.atomic import atomic_dir, write_colmap_model, write_json
from pme_sfm.errors import InputError, ReconstructionError
from pme_sfm.options import BOOL, Items, Number, OneOf, merge_options
from pme_sfm.reconstruction import mapping
from pme_sfm.reconstruction.rigidity import rigidity_scale
from pme_sfm.reconstruction.rigidity import squared_error as _squared_error
from pme_sfm.scene import CAMERA_MODELS, Camera, load_json, parse_camera, write_cameras

logger = logging.getLogger(__name__)

MODES = ("known", "refine", "unknown")
# COLMAP's single-focal model for each two-focal one (square pixels), distortion 0
SQUARE_MODELS = {"PINHOLE": "SIMPLE_PINHOLE", "OPENCV": "SIMPLE_PINHOLE", "FULL_OPENCV": "SIMPLE_PINHOLE"}
# a focal length beyond this x the image side (a 2.9 deg field of view) is a pass 1 that drifted towards an
# affine camera (seen: 10^7 px on the Pose2Sim videos with one focal length per camera in pass 1)
MAX_FOCAL_SIDES = 20.0

default_conf = {
    "mode": "known",                  # known | refine | unknown
    "focal_prior": 1.2,               # unknown: initial focal = this x max(width, height) (COLMAP's prior)
    "refine_principal_point": False,  # also refine the principal point (weakly constrained by people)
    "refine_extra_params": False,     # also refine distortion
    "abs_pose_refine_focal_length": True,  # the mapper's absolute-pose step refines the focal length too
    "probe_rel": 0.05,                # sensitivity probe: focal held at +- this fraction
    "max_focal_std_rel": 0.02,        # warn when a focal's standard error (probed) exceeds this fraction
    "rigidity_scale": True,           # rescale all pass-1 focals together to make the people's bones rigid
    "rigidity_scale_range": [0.7, 1.4],  # the common focal scales searched (relative to pass 1)
    "square_pixels": True,            # unknown: one focal length for x and y (fx = fy) after pass 1, whose
                                      # fy came out 1.4-2.8% short on the synthetic scene (fx within 1%)
}
option_constraints = {
    "mode": OneOf(MODES), "focal_prior": Number(0.1, 10), "refine_principal_point": BOOL,
    "refine_extra_params": BOOL, "abs_pose_refine_focal_length": BOOL, "probe_rel": Number(0, 0.5, low_open=True),
    "max_focal_std_rel": Number(0, 1, low_open=True), "rigidity_scale": BOOL, "square_pixels": BOOL,
    "rigidity_scale_range": Items((Number(0.1, 1.0, high_open=True), Number(1.0, 10.0, low_open=True)))}


def check_conf(config: dict | None) -> dict:
    return merge_options(config, default_conf, "intrinsics", option_constraints)


def initial_cameras(cameras_json: Path, conf: dict) -> dict[str, Camera]:
    """The cameras to start from: cameras.json's (known, refine) or built from model + size (unknown)."""
    data = load_json(cameras_json)
    if not isinstance(data, dict) or not isinstance(data.get("cameras"), dict) or not data["cameras"]:
        raise InputError(f'{cameras_json}: expected {{"cameras": {{"<name>": {{...}}}}}}')
    out = {}
    for name, entry in data["cameras"].items():
        if conf["mode"] != "unknown":
            out[name] = parse_camera(name, entry, cameras_json)
            continue
        if not isinstance(entry, dict):
            raise InputError(f"{cameras_json}: camera {name!r}: expected an object with model, width, height")
        if "params" in entry:
            raise InputError(f"{cameras_json}: camera {name!r} has params, but --intrinsics unknown ignores "
                             "them; use --intrinsics refine to start from them, or remove them")
        model = entry.get("model", "PINHOLE")
        if model not in CAMERA_MODELS:
            raise InputError(f"{cameras_json}: camera {name!r}: unknown camera model {model!r}")
        try:
            w, h = int(entry["width"]), int(entry["height"])
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{cameras_json}: camera {name!r}: width and height (integers) are needed") from None
        f = conf["focal_prior"] * max(w, h)
        values = {"f": f, "fx": f, "fy": f, "cx": (w - 1) / 2.0, "cy": (h - 1) / 2.0}
        params = [values.get(k, 0.0) for k in CAMERA_MODELS[model]]
        out[name] = parse_camera(name, {"model": model, "width": w, "height": h, "params": params}, cameras_json)
    return out


def write_view(scene_dir: Path, cameras: dict[str, Camera], out: Path, extra: dict | None = None) -> Path:
    """A scene folder at ``out`` with ``cameras`` in its cameras.json and everything else of
    ``scene_dir`` (poses/, videos/, images/, gt/) linked, not copied. cameras.json keeps each
    camera's other keys (e.g. fps)."""
    scene_dir = Path(scene_dir)
    raw = load_json(scene_dir / "cameras.json").get("cameras", {})
    with atomic_dir(out, overwrite=True) as tmp:
        write_cameras(tmp / "cameras.json", cameras)
        data = json.loads((tmp / "cameras.json").read_text())
        for name, entry in data["cameras"].items():
            old = raw.get(name, {})
            entry.update({k: v for k, v in (old.items() if isinstance(old, dict) else ())
                          if k not in entry})
        if extra:
            data.update(extra)
        write_json(tmp / "cameras.json", data)
        for sub in ("poses", "videos", "images", "gt"):
            if (scene_dir / sub).exists():
                os.symlink((scene_dir / sub).resolve(), tmp / sub)
    return out


def mapper_refine_options(conf: dict) -> dict:
    """Reconstruct-stage overrides that let pycolmap's BA refine the intrinsics during mapping."""
    pp, extra = conf["refine_principal_point"], conf["refine_extra_params"]
    return {"incremental_options": {"ba_refine_focal_length": True, "ba_refine_principal_point": pp,
                                    "ba_refine_extra_params": extra,
                                    "mapper": {"abs_pose_refine_focal_length": conf["abs_pose_refine_focal_length"],
                                               "abs_pose_refine_extra_params": extra}},
            "global_options": {"mapper": {"bundle_adjustment": {"refine_focal_length": True,
                                                                "refine_principal_point": pp,
                                                                "refine_extra_params": extra}}}}


def model_cameras(model_dir: Path, cameras: dict[str, Camera]) -> dict[str, Camera]:
    """The intrinsics of a COLMAP model's cameras (named by their images), back in OpenCV pixels and
    in the model of ``cameras`` (``in_model``)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    out = dict(cameras)
    for img in rec.images.values():
        if img.name not in cameras or not img.has_pose:
            continue
        cam = rec.cameras[img.camera_id]
        params = np.array(cam.params, float)
        names = CAMERA_MODELS[cam.model.name]
        params[names.index("cx")] -= 0.5
        params[names.index("cy")] -= 0.5
        c = cameras[img.name]
        out[img.name] = in_model(Camera(c.name, cam.model.name, c.width, c.height, params), c.model)
    return out


def in_model(cam: Camera, model: str) -> Camera:
    """``cam`` in ``model``'s parameters: f = fx = fy between single- and two-focal models, the
    distortion terms by name (SIMPLE_RADIAL's k is k1), those ``cam`` lacks 0."""
    if model == cam.model:
        return cam
    named = dict(zip(CAMERA_MODELS[cam.model], (float(p) for p in cam.params)))
    K = cam.K
    named.update(fx=K[0, 0], fy=K[1, 1], f=0.5 * (K[0, 0] + K[1, 1]), cx=K[0, 2], cy=K[1, 2])
    named.setdefault("k1", named.get("k", 0.0))
    named.setdefault("k", named["k1"])
    params = [named.get(key, 0.0) for key in CAMERA_MODELS[model]]
    return Camera(cam.name, model, cam.width, cam.height, np.array(params, float))


def square_pixel_model(model_dir: Path, out: Path) -> Path:
    """The pass-1 model with one focal length per camera (square pixels: f = sqrt(fx fy)) and its
    poses, points and focal lengths bundle-adjusted again (pycolmap's BA), written to ``out``.
    Reprojection barely sees a common error of all the fy (the cameras look about level: it
    stretches the people vertically), so pass 1's aspect ratios are not the cameras'. Cameras with
    distortion keep their model."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    for camera_id, cam in list(rec.cameras.items()):
        params = np.array(cam.params, float)
        if cam.model.name not in SQUARE_MODELS or np.any(params[list(cam.extra_params_idxs())]):
            continue
        fx, fy = params[list(cam.focal_length_idxs())]
        cx, cy = params[list(cam.principal_point_idxs())]
        rec.cameras[camera_id] = pycolmap.Camera(model=SQUARE_MODELS[cam.model.name], width=cam.width,
                                                 height=cam.height, params=[np.sqrt(fx * fy), cx, cy],
                                                 camera_id=camera_id)
    mapping.bundle_adjust(rec, max_num_iterations=200, refine_intrinsics=(True, False, False), constant_cameras=[])
    return write_colmap_model(rec, out)


def check_focals(cameras: dict[str, Camera]) -> None:
    """A ReconstructionError naming the cameras whose estimated focal length is out of bounds."""
    bad = [f"{n} (f = {c.K[0, 0]:.0f} px)" for n, c in cameras.items()
           if not 0 < c.K[0, 0] <= MAX_FOCAL_SIDES * max(c.width, c.height)]
    if bad:
        raise ReconstructionError(f"intrinsics: the people do not pin the focal length of {', '.join(bad)}: "
                                  "give approximate intrinsics and use --intrinsics refine")


def focal_sensitivity(model_dir: Path, probe_rel: float) -> dict[str, dict]:
    """How well the data pin each camera's focal length: that focal held at 1 -+ ``probe_rel`` times
    its value, everything else (poses, points, other focals) re-adjusted; with the cost rising as
    a (df/f)^2 and sigma^2 = cost / residuals, the focal's standard error is sqrt(sigma^2 / a).
    Returns per camera {focal_std_rel, mean_reprojection_px at (-, 0, +)}."""
    import pycolmap

    out = {}
    names = {img.camera_id: img.name for img in pycolmap.Reconstruction(str(model_dir)).images.values()
             if img.has_pose}
    for camera_id, name in names.items():
        costs, errs = [], []
        for k in (1 - probe_rel, 1.0, 1 + probe_rel):
            rec = pycolmap.Reconstruction(str(model_dir))
            cam = rec.cameras[camera_id]
            params = np.array(cam.params)
            for i in cam.focal_length_idxs():
                params[i] *= k
            cam.params = params
            mapping.bundle_adjust(rec, max_num_iterations=50, refine_intrinsics=(True, False, False),
                                  constant_cameras=[camera_id])
            c, n = _squared_error(rec)
            costs.append(c)
            errs.append(float(rec.compute_mean_reprojection_error()))
        out[name] = {"focal_std_rel": round(_std_from_probe(costs, n, probe_rel), 5),
                     "mean_reprojection_px": [round(e, 4) for e in errs]}
    return out


def rescale_focals(cameras: dict[str, Camera], scale: float) -> dict[str, Camera]:
    out = {}
    for name, c in cameras.items():
        params = np.array(c.params, float)
        for k in ("f", "fx", "fy"):
            if k in CAMERA_MODELS[c.model]:
                params[CAMERA_MODELS[c.model].index(k)] *= scale
        out[name] = Camera(c.name, c.model, c.width, c.height, params)
    return out


def _std_from_probe(costs: list[float], n: int, probe_rel: float) -> float:
    """A focal's relative standard error from the costs at (1 - probe, 1, 1 + probe): with the cost
    rising as a (df/f)^2 and sigma^2 = cost / residuals, sqrt(sigma^2 / a)."""
    rise = 0.5 * (costs[0] + costs[2]) - costs[1]
    return probe_rel * float(np.sqrt(costs[1] / max(n, 1) / rise)) if rise > 0 else float("inf")


def model_keys(pass_dir: Path) -> dict[str, np.ndarray]:
    index = np.load(Path(pass_dir) / "keypoints_index.npz")
    return {str(name): index[f"keys_{name}"] for name in index["cameras"]}


def _camera_entry(cam: Camera, est: Camera, sens: dict | None, conf: dict) -> dict:
    f0, f1 = 0.5 * (cam.K[0, 0] + cam.K[1, 1]), 0.5 * (est.K[0, 0] + est.K[1, 1])
    entry = {"model": cam.model, "initial_params": [round(float(p), 4) for p in cam.params],
             "estimated_params": [round(float(p), 4) for p in est.params],
             "focal_change_rel": round(f1 / f0 - 1.0, 5), "registered_in_pass1": sens is not None}
    if sens is not None:
        entry["sensitivity"] = {"probe_rel": conf["probe_rel"], **sens}
    return entry


def focal_warnings(sens: dict[str, dict], common_std: float, rigid: dict | None, conf: dict) -> list[str]:
    """Say when the data do not pin the focal lengths, with the measured figures."""
    limit, probe = conf["max_focal_std_rel"], 100 * conf["probe_rel"]
    weak = [f"{n} (standard error {100 * e['focal_std_rel']:.1f}% of the focal length, from +-{probe:.0f}% probes)"
            for n, e in sens.items() if e["focal_std_rel"] > limit]
    out = ["the people do not constrain the focal length of " + ", ".join(weak)] if weak else []
    if common_std > limit:
        out.append(f"the people do not constrain the focal lengths together: standard error "
                   f"{100 * common_std:.1f}% when all are scaled at once (+-{probe:.0f}% probes)")
    if rigid is not None and abs(rigid["scale"] - 1.0) > limit:
        out.append(f"the reprojection errors and the rigidity of the people's bones disagree about the focal "
                   f"lengths by {100 * (rigid['scale'] - 1):+.1f}% (bone length variation "
                   f"{rigid['rigidity_at_1']:.4f} at the reprojection's focal lengths, {rigid['rigidity']:.4f} "
                   f"at x{rigid['scale']:.3f}, which is used): treat the focal lengths as uncertain by about that")
    return out


def estimate(scene_dir: Path, identities: Path, out_dir: Path, reconstruct_conf: dict, conf: dict,
             initial: dict[str, Camera]) -> tuple[Path, dict]:
    """Pass 1 with the intrinsics refined by pycolmap's BA, the focals then rescaled together by
    ``rigidity_scale``; returns (the calibrated scene view, report)."""
    from pme_sfm.reconstruction import reconstruct

    work = Path(out_dir) / "intrinsics"
    pass1 = work / "pass1"
    rc = {**reconstruct_conf, **mapper_refine_options(conf), "overwrite": True}
    reconstruct.main(scene_dir, identities, pass1, rc)
    model = pass1 / "sparse" / "0"
    if conf["square_pixels"] and conf["mode"] == "unknown":
        model = square_pixel_model(model, work / "square")
    estimated = model_cameras(model, initial)
    check_focals(estimated)
    sens = focal_sensitivity(model, conf["probe_rel"])
    rigid, common_std = None, float("nan")
    if conf["rigidity_scale"]:
        rigid = rigidity_scale(model, model_keys(pass1), tuple(conf["rigidity_scale_range"]), conf["probe_rel"])
        import pycolmap

        n = _squared_error(pycolmap.Reconstruction(str(model)))[1]
        common_std = _std_from_probe(rigid["probe_costs"], n, conf["probe_rel"])
        if rigid["curve"]:
            rigid["rigidity_at_1"] = next(r for s, r, _ in rigid["curve"] if s == 1.0)
            rigid["rigidity"] = min(r for _, r, _ in rigid["curve"] if r is not None)
            estimated.update(rescale_focals({k: estimated[k] for k in sens}, rigid["scale"]))
        else:
            rigid = None
    report = {"mode": conf["mode"], "method": "pycolmap bundle adjustment (refine_focal_length) in pass 1 (then "
              f"one focal length per camera: {bool(conf['square_pixels'] and conf['mode'] == 'unknown')}), all "
              "focals rescaled together to make the people's bones most rigid (rigidity_scale), then a "
              "reconstruction with the estimate fixed", "focal_std_rel_common": round(common_std, 5),
              "rigidity": rigid,
              "cameras": {n: _camera_entry(c, estimated[n], sens.get(n), conf) for n, c in initial.items()}}
    warnings = focal_warnings(sens, common_std, rigid, conf)
    for msg in warnings:
        logger.warning("intrinsics: %s", msg)
    if warnings:
        report["warnings"] = warnings
    calibrated = write_view(scene_dir, estimated, work / "calibrated")
    logger.info("intrinsics (%s): %s", conf["mode"], ", ".join(
        f"{n} f {100 * e['focal_change_rel']:+.1f}%" for n, e in report["cameras"].items()))
    return calibrated, report


def add_to_report(out_dir: Path, report: dict) -> None:
    path = Path(out_dir) / "report.json"
    if path.is_file():
        data = json.loads(path.read_text())
        data["intrinsics"] = report
        write_json(path, data)
