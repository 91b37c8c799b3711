"""`pme-sfm merge HUMAN_MODEL SCENE_MODEL -o OUT`: bring a background (SIFT) model into the people's metric frame.

The human-based model (cameras from joints, ``pme-sfm reconstruct``) and a separately built scene
model (e.g. the SIFT-only model of ``tools/sift_baseline.py``, or any COLMAP model of the same cameras)
share images: one image per static camera, matched by name (a file extension such as ``.png``
is ignored, so ``cam0`` and ``cam0.png`` are the same image). A similarity scene->human is fitted
on the shared images: with 3 or more non-collinear shared camera centres by
``pycolmap.estimate_sim3d_robust`` (LO-RANSAC on the centres), otherwise (2 shared cameras, or
collinear centres) from the camera orientations (rotation average) plus the centres (scale and
translation by least squares).

The merged model (``OUT/sparse/0``):
- cameras, images, poses and 3D points of the human model, unchanged, with their ids;
- the scene model's 3D points mapped by the similarity, with new point ids; their observations in
  shared images are appended after the human image's own 2D points (point2D index offset by the
  human image's ``num_points2D``), so human point2D indices stay valid;
- registered scene images without a human counterpart, posed by the similarity, with new image
  ids (after the largest human image id) and new camera ids (after the largest human camera id).
Also ``OUT/points.ply`` (all merged 3D points with their colours, outliers removed) and
``OUT/merge.json`` (the similarity, shared images, per-image centre residuals).
"""
from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm.alignment import line_spread
from pme_sfm.errors import InputError, StageError
from pme_sfm.geometry import Similarity, image_cam_from_world
from pme_sfm.options import BOOL, POSITIVE, Number, merge_options
from pme_sfm.scene import IMAGE_EXTENSIONS

logger = logging.getLogger(__name__)

default_conf = {
    "max_center_error_rel": 0.05,  # RANSAC threshold on camera centres, fraction of the human cameras' extent
    "min_shared_images": 2,        # fewer shared registered images: InputError
    "ply_voxel_size": None,        # voxel down-sampling of OUT/points.ply (model units); None = off
    "ply_outlier_std": 2.0,        # statistical outlier removal of OUT/points.ply; None = off
    "overwrite": False,            # replace an existing OUT (only one that pme_sfm wrote)
}
option_constraints = {
    "max_center_error_rel": Number(0, 10, low_open=True),
    "min_shared_images": Number(2, 10**6, integer=True),
    "ply_voxel_size": (POSITIVE, None),
    "ply_outlier_std": (POSITIVE, None),
    "overwrite": BOOL,
}


def image_key(name: str) -> str:
    """Name used to pair images of two models: the image name without an image-file extension."""
    p = Path(name)
    return p.with_suffix("").as_posix() if p.suffix.lower() in IMAGE_EXTENSIONS else name


def read_model(path: str | Path):
    """pycolmap.Reconstruction from a COLMAP model folder (binary or text); InputError naming it otherwise."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: model folder not found")
    if not any((path / f"cameras{ext}").is_file() for ext in (".bin", ".txt")):
        sub = path / "sparse" / "0"
        if sub.is_dir():
            return read_model(sub)
        raise InputError(f"{path}: not a COLMAP model folder (no cameras.bin/.txt, images, points3D)")
    from pme_sfm import child_process

    check_binary_counts(path)
    # A corrupt model can make pycolmap allocate without bound or loop for ever: it is read once
    # in a child with a memory and time limit, and only a model that read there is read here.
    try:
        child_process.call(_probe_model, (str(path),), timeout_s=MODEL_READ_TIMEOUT_S,
                           what=f"reading the COLMAP model {path}")
    except StageError as e:
        raise InputError(f"{path}: cannot read the COLMAP model ({str(e).split(' failed: ')[-1]})") from None
    return pycolmap.Reconstruction(str(path))


MODEL_READ_TIMEOUT_S = 300.0
# The fewest bytes one record of each binary model file takes (fewer than COLMAP writes: the check
# can only miss a corrupt file, never refuse a good one).
_MIN_RECORD_BYTES = {"cameras.bin": 40, "images.bin": 64, "points3D.bin": 43, "rigs.bin": 8, "frames.bin": 16}


def check_binary_counts(path: Path) -> None:
    """InputError when a binary model file claims more records than its size can hold: pycolmap
    would loop for minutes over a count like 10^18 read from a corrupt header."""
    for name, min_bytes in _MIN_RECORD_BYTES.items():
        file = path / name
        if not file.is_file():
            continue
        size = file.stat().st_size
        with open(file, "rb") as f:
            head = f.read(8)
        if len(head) < 8:
            raise InputError(f"{file}: truncated ({size} bytes, not even a record count)")
        count = int.from_bytes(head, "little")
        if count * min_bytes > size - 8:
            raise InputError(f"{file}: claims {count} records but holds {size} bytes: corrupt or truncated")


def _probe_model(path: str) -> int:
    """Read the model at ``path`` under a memory limit (the process's size now + 256 MiB + 64 x the
    files: a real model needs a few times its files' size); returns its number of points. Runs in
    a child process."""
    import resource

    import pycolmap

    files = sum(f.stat().st_size for f in Path(path).iterdir() if f.is_file())
    with open("/proc/self/statm") as f:
        vsize = int(f.read().split()[0]) * resource.getpagesize()
    limit = vsize + 256 * 2**20 + 64 * files
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    try:
        return pycolmap.Reconstruction(path).num_points3D()
    except MemoryError:
        raise ValueError("it would need more memory than its size allows: corrupt") from None


def shared_images(human, scene) -> dict[str, tuple[int, int]]:
    """{image key: (human image id, scene image id)} of images registered in both models."""
    h = {image_key(img.name): iid for iid, img in human.images.items() if img.has_pose}
    s = {image_key(img.name): iid for iid, img in scene.images.items() if img.has_pose}
    return {k: (h[k], s[k]) for k in sorted(set(h) & set(s))}


def _rotation_average(rotations: list[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotations [3 x 3]."""
    U, _, Vt = np.linalg.svd(np.sum(rotations, axis=0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1, 1, -1]) @ Vt
    return R


def fit_scene_to_human(poses_scene: dict[str, tuple], poses_human: dict[str, tuple],
                       max_center_error: float) -> tuple[Similarity, str]:
    """Similarity human_from_scene from the poses of shared cameras {key: (R, t)} (world->camera).

    Returns (similarity, method) with method "sim3d_robust" (>= 3 non-collinear centres) or
    "rotations+centres". Raises InputError with fewer than 2 shared cameras.
    """
    import pycolmap

    keys = sorted(set(poses_scene) & set(poses_human))
    if len(keys) < 2:
        raise InputError(f"only {len(keys)} shared registered image(s) {keys}; need at least 2")
    c_s = np.array([-poses_scene[k][0].T @ poses_scene[k][1] for k in keys])
    c_h = np.array([-poses_human[k][0].T @ poses_human[k][1] for k in keys])
    if len(keys) >= 3 and line_spread(c_h) > 1e-2:
        opts = pycolmap.RANSACOptions()
        opts.max_error = float(max_center_error)
        res = pycolmap.estimate_sim3d_robust(c_s, c_h, opts)  # {tgt_from_src, num_inliers, inlier_mask}
        if res is not None and res["num_inliers"] >= 3:
            sim = res["tgt_from_src"]
            if res["num_inliers"] < len(keys):
                logger.warning("merge: camera centres of %s disagree between the models (outliers)",
                               [k for k, ok in zip(keys, res["inlier_mask"]) if not ok])
            return Similarity(sim.scale, sim.rotation.matrix(), sim.translation), "sim3d_robust"
        logger.warning("merge: robust similarity on %d camera centres failed; using orientations", len(keys))
    # R_human = R_scene @ R_sim^T for every camera (Similarity.apply_to_camera)
    R = _rotation_average([poses_human[k][0].T @ poses_scene[k][0] for k in keys])
    ds, dh = c_s - c_s.mean(0), c_h - c_h.mean(0)
    denom = float(np.sum(ds * ds))
    if denom <= 1e-18:
        raise InputError(f"shared cameras {keys} have the same centre in the scene model; cannot fit a scale")
    scale = float(np.sum(dh * (ds @ R.T))) / denom
    if scale <= 0:
        raise InputError(f"shared cameras {keys}: the fitted scale is not positive ({scale:.3g}); "
                         "the models disagree")
    t = c_h.mean(0) - scale * R @ c_s.mean(0)
    return Similarity(scale, R, t), "rotations+centres"


def merge_reconstructions(human, scene, sim: Similarity):
    """New pycolmap.Reconstruction: the human model plus the scene model mapped by ``sim`` (see module doc).

    Returns (merged, info) with info {"scene_image_ids": {scene id: merged id},
    "num_scene_points": int, "num_human_points": int}.
    """
    import pycolmap

    merged = pycolmap.Reconstruction()
    for cam_id, cam in human.cameras.items():
        _copy_camera(merged, cam, cam_id)
    plan = _plan_scene_images(merged, human, scene)
    offsets = _add_images(merged, human, scene, sim, plan)
    for pt in human.points3D.values():
        track = pycolmap.Track()
        for el in pt.track.elements:
            if el.image_id in offsets:
                track.add_element(el.image_id, el.point2D_idx)
        merged.add_point3D(np.asarray(pt.xyz, float), track, np.asarray(pt.color, np.uint8))
    for pt in scene.points3D.values():
        track = pycolmap.Track()
        for el in pt.track.elements:
            mid = plan.scene_to_merged.get(el.image_id)
            if mid is not None:
                track.add_element(mid, offsets[mid] + el.point2D_idx)
        merged.add_point3D(sim.apply(np.asarray(pt.xyz, float)), track, np.asarray(pt.color, np.uint8))
    return merged, {"scene_image_ids": plan.scene_to_merged, "num_scene_points": scene.num_points3D(),
                    "num_human_points": human.num_points3D()}


def _copy_camera(merged, cam, camera_id: int) -> None:
    import pycolmap

    new = pycolmap.Camera(model=cam.model_name, width=cam.width, height=cam.height,
                          params=np.asarray(cam.params), camera_id=camera_id)
    new.has_prior_focal_length = cam.has_prior_focal_length
    merged.add_camera_with_trivial_rig(new)


@dataclass
class _ScenePlan:
    scene_to_merged: dict[int, int]      # scene image id -> merged image id
    extra_xy: dict[int, np.ndarray]      # merged image id -> the scene image's 2D points, appended
    scene_only: list[tuple[int, int]]    # (scene id, merged id) of images the human model lacks
    scene_cameras: dict[int, int]        # scene camera id -> merged camera id (scene-only images)


def _plan_scene_images(merged, human, scene) -> _ScenePlan:
    """Where each posed scene image goes: onto the human image of the same camera, or a new image
    (its camera copied into ``merged``)."""
    by_key = {image_key(img.name): iid for iid, img in human.images.items() if img.has_pose}
    plan = _ScenePlan({}, {}, [], {})
    next_image = max(human.images, default=0) + 1
    next_camera = max(human.cameras, default=0) + 1
    for sid, simg in scene.images.items():
        if not simg.has_pose:
            continue
        xy = np.array([p.xy for p in simg.points2D], float).reshape(-1, 2)
        hid = by_key.get(image_key(simg.name))
        if hid is None:
            if simg.camera_id not in plan.scene_cameras:
                plan.scene_cameras[simg.camera_id] = next_camera
                _copy_camera(merged, scene.cameras[simg.camera_id], next_camera)
                next_camera += 1
            hid = next_image
            plan.scene_only.append((sid, hid))
            next_image += 1
        plan.scene_to_merged[sid] = hid
        plan.extra_xy[hid] = xy
    return plan


def _add_images(merged, human, scene, sim: Similarity, plan: _ScenePlan) -> dict[int, int]:
    """The human images with the scene's 2D points appended, then the scene-only images (posed by ``sim``).
    Returns {merged image id: row of its first appended scene point}."""
    import pycolmap

    offsets: dict[int, int] = {}
    for hid, himg in human.images.items():
        if not himg.has_pose:
            continue
        own = [pycolmap.Point2D(np.asarray(p.xy, float)) for p in himg.points2D]
        offsets[hid] = len(own)
        own += [pycolmap.Point2D(xy) for xy in plan.extra_xy.get(hid, np.zeros((0, 2)))]
        img = pycolmap.Image(name=himg.name, camera_id=himg.camera_id, image_id=hid)
        img.points2D = own
        merged.add_image_with_trivial_frame(img, himg.cam_from_world())
    for sid, mid in plan.scene_only:
        simg = scene.images[sid]
        R, t = sim.apply_to_camera(*image_cam_from_world(simg))
        img = pycolmap.Image(name=simg.name, camera_id=plan.scene_cameras[simg.camera_id], image_id=mid)
        img.points2D = [pycolmap.Point2D(xy) for xy in plan.extra_xy[mid]]
        offsets[mid] = 0
        merged.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    return offsets


def main(human_model: str | Path, scene_model: str | Path, out_dir: str | Path,
         config: dict | None = None) -> Path:
    """Merge ``scene_model`` into ``human_model``'s frame; writes OUT/sparse/0, OUT/points.ply,
    OUT/merge.json. Returns ``out_dir``."""
    from pme_sfm.atomic import atomic_dir, write_colmap_model, write_json
    from pme_sfm.export.pointcloud import write_point_cloud

    conf = merge_options(config, default_conf, "merge", option_constraints)
    human_model, scene_model, out_dir = Path(human_model), Path(scene_model), Path(out_dir)
    human, scene = read_model(human_model), read_model(scene_model)
    shared = shared_images(human, scene)
    if len(shared) < int(conf["min_shared_images"]):
        raise InputError(
            f"{scene_model}: shares {len(shared)} registered image(s) with {human_model} "
            f"(need {conf['min_shared_images']}); images are paired by name without extension: "
            f"human {sorted(image_key(i.name) for i in human.images.values())}, "
            f"scene {sorted(image_key(i.name) for i in scene.images.values())}")
    poses_h = {k: image_cam_from_world(human.images[h]) for k, (h, _) in shared.items()}
    poses_s = {k: image_cam_from_world(scene.images[s]) for k, (_, s) in shared.items()}
    centers_h = np.array([-R.T @ t for R, t in poses_h.values()])
    extent = float(np.max(np.linalg.norm(centers_h[:, None] - centers_h[None], axis=-1)))
    sim, method = fit_scene_to_human(poses_s, poses_h, conf["max_center_error_rel"] * max(extent, 1e-9))
    residuals = {}
    for k in shared:
        R, t = sim.apply_to_camera(*poses_s[k])
        residuals[k] = float(np.linalg.norm(-R.T @ t - (-poses_h[k][0].T @ poses_h[k][1])))
    logger.info("merge: %d shared images, %s, scale %.4f, centre residual max %.3g", len(shared), method,
                sim.scale, max(residuals.values()))
    merged, info = merge_reconstructions(human, scene, sim)
    with atomic_dir(out_dir, overwrite=bool(conf["overwrite"]), inputs=[human_model, scene_model]) as tmp:
        write_colmap_model(merged, tmp / "sparse" / "0")
        pts = np.array([p.xyz for p in merged.points3D.values()], float).reshape(-1, 3)
        cols = np.array([p.color for p in merged.points3D.values()], np.uint8).reshape(-1, 3)
        if len(pts):
            write_point_cloud(tmp / "points.ply", pts, cols, voxel_size=conf["ply_voxel_size"],
                              outlier_std=conf["ply_outlier_std"])
        write_json(tmp / "merge.json", {
            "human_model": str(human_model), "scene_model": str(scene_model),
            "method": method, "shared_images": sorted(shared),
            "human_from_scene": {"scale": sim.scale, "R": sim.R.tolist(), "t": sim.t.tolist()},
            "center_residuals": residuals,
            "num_human_points": info["num_human_points"], "num_scene_points": info["num_scene_points"],
            "num_images": merged.num_images(),
        })
    return out_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("human_model", type=Path, help="COLMAP model folder of the people-based reconstruction")
    parser.add_argument("scene_model", type=Path, help="COLMAP model folder of the background (SIFT) reconstruction")
    parser.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    parser.add_argument("--max-center-error-rel", type=float, default=default_conf["max_center_error_rel"],
                        help="RANSAC threshold on camera centres, fraction of the camera extent")
    parser.add_argument("--voxel-size", type=float, default=None,
                        help="voxel down-sampling of points.ply (model units)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace OUT if it exists (only a folder pme_sfm wrote)")


def options_from_flags(args: argparse.Namespace) -> dict:
    return {"max_center_error_rel": args.max_center_error_rel, "ply_voxel_size": args.voxel_size,
            "overwrite": args.overwrite}


def cli(args: argparse.Namespace) -> int:
    from pme_sfm.options import command_line_options

    out = main(args.human_model, args.scene_model, args.output, command_line_options(args, options_from_flags))
    logger.info("merged model: %s", out / "sparse" / "0")
    return 0
