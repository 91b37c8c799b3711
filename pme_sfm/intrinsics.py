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
OUT/intrinsics/pass1; its cameras' intrinsics are the estimate. The final reconstruction then runs
with them as known intrinsics (OUT/intrinsics/calibrated: the scene with the estimated cameras.json),
so the exported cameras.toml, rig.json, the COLMAP model and the skeletons all carry them.
Sensitivity: on the pass-1 model the focal length of each camera in turn is held at +-``probe_rel``
and everything else re-adjusted; the rise of the squared reprojection errors gives the focal's
standard error (a warning names the cameras where it exceeds ``max_focal_std_rel``).

Outputs: report.json ``intrinsics``: mode, per camera the initial and estimated params, the focal
change (relative), the sensitivity (px of mean reprojection error per probe).
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np

from pme_sfm.atomic import atomic_dir, write_json
from pme_sfm.errors import InputError
from pme_sfm.options import BOOL, Number, OneOf, merge_options
from pme_sfm.scene import CAMERA_MODELS, Camera, load_json, parse_camera, write_cameras

logger = logging.getLogger(__name__)

MODES = ("known", "refine", "unknown")

default_conf = {
    "mode": "known",                  # known | refine | unknown
    "focal_prior": 1.2,               # unknown: initial focal = this x max(width, height) (COLMAP's prior)
    "refine_principal_point": False,  # also refine the principal point (weakly constrained by people)
    "refine_extra_params": False,     # also refine distortion
    "abs_pose_refine_focal_length": True,  # the mapper's absolute-pose step refines the focal length too
    "probe_rel": 0.05,                # sensitivity probe: focal held at +- this fraction
    "max_focal_std_rel": 0.02,        # warn when a focal's standard error (probed) exceeds this fraction
}
option_constraints = {
    "mode": OneOf(MODES), "focal_prior": Number(0.1, 10), "refine_principal_point": BOOL,
    "refine_extra_params": BOOL, "abs_pose_refine_focal_length": BOOL, "probe_rel": Number(0, 0.5, low_open=True),
    "max_focal_std_rel": Number(0, 1, low_open=True)}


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
    """The intrinsics of a COLMAP model's cameras (named by their images), back in OpenCV pixels."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    out = dict(cameras)
    for img in rec.images.values():
        if img.name not in cameras or not img.has_pose:
            continue
        cam = rec.cameras[img.camera_id]
        params = np.array(cam.params, float)
        names = CAMERA_MODELS[cameras[img.name].model]
        params[names.index("cx")] -= 0.5
        params[names.index("cy")] -= 0.5
        c = cameras[img.name]
        out[img.name] = Camera(c.name, c.model, c.width, c.height, params)
    return out


def _squared_error(rec) -> tuple[float, int]:
    """(sum of squared reprojection errors (px^2, each track's mean error per observation), residuals)."""
    rec.update_point_3d_errors()
    cost, n = 0.0, 0
    for p in rec.points3D.values():
        k = p.track.length()
        cost += float(p.error) ** 2 * k
        n += 2 * k
    return cost, n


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
            opts = pycolmap.BundleAdjustmentOptions()
            opts.refine_focal_length = True
            opts.refine_principal_point = opts.refine_extra_params = False
            opts.print_summary = False
            opts.ceres.solver_options.num_threads = 1
            opts.ceres.solver_options.max_num_iterations = 50
            cfg = pycolmap.BundleAdjustmentConfig()
            for image_id, image in rec.images.items():
                if image.has_pose:
                    cfg.add_image(image_id)
            cfg.set_constant_cam_intrinsics(camera_id)
            cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
            pycolmap.create_default_bundle_adjuster(opts, cfg, rec).solve()
            c, n = _squared_error(rec)
            costs.append(c)
            errs.append(float(rec.compute_mean_reprojection_error()))
        rise = 0.5 * (costs[0] + costs[2]) - costs[1]
        sigma2 = costs[1] / max(n, 1)
        std = probe_rel * np.sqrt(sigma2 / rise) if rise > 0 else float("inf")
        out[name] = {"focal_std_rel": round(float(std), 5),
                     "mean_reprojection_px": [round(e, 4) for e in errs]}
    return out


def estimate(scene_dir: Path, identities: Path, out_dir: Path, reconstruct_conf: dict, conf: dict,
             initial: dict[str, Camera]) -> tuple[Path, dict]:
    """Pass 1 with the intrinsics refined by pycolmap's BA; returns (the calibrated scene view, report)."""
    from pme_sfm.reconstruction import reconstruct

    work = Path(out_dir) / "intrinsics"
    pass1 = work / "pass1"
    rc = {**reconstruct_conf, **mapper_refine_options(conf), "overwrite": True}
    reconstruct.main(scene_dir, identities, pass1, rc)
    estimated = model_cameras(pass1 / "sparse" / "0", initial)
    sens = focal_sensitivity(pass1 / "sparse" / "0", conf["probe_rel"])
    report = {"mode": conf["mode"], "method": "pycolmap bundle adjustment (refine_focal_length) in pass 1, "
              "then a reconstruction with the estimate fixed", "cameras": {}}
    weak = []
    for name, cam in initial.items():
        est = estimated[name]
        f0, f1 = 0.5 * (cam.K[0, 0] + cam.K[1, 1]), 0.5 * (est.K[0, 0] + est.K[1, 1])
        entry = {"model": cam.model, "initial_params": [round(float(p), 4) for p in cam.params],
                 "estimated_params": [round(float(p), 4) for p in est.params],
                 "focal_change_rel": round(f1 / f0 - 1.0, 5), "registered_in_pass1": name in sens}
        if name in sens:
            entry["sensitivity"] = {"probe_rel": conf["probe_rel"], **sens[name]}
            if sens[name]["focal_std_rel"] > conf["max_focal_std_rel"]:
                weak.append(f"{name} (standard error {100 * sens[name]['focal_std_rel']:.1f}% of the focal "
                            f"length, from +-{100 * conf['probe_rel']:.0f}% probes)")
        report["cameras"][name] = entry
    if weak:
        msg = "the people do not constrain the focal length of " + ", ".join(weak)
        logger.warning("intrinsics: %s", msg)
        report["warnings"] = [msg]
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
