"""Camera poses: pycolmap mappers, track clean-up, bundle adjustment, models from fixed poses.

Every pixel threshold is a multiple of the detector's joint noise (``joint_noise_px``): COLMAP's
defaults are tuned for sub-pixel SIFT and fragment tracks of human joints (see the pycolmap notes).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm.atomic import write_colmap_model
from pme_sfm.errors import ReconstructionError
from pme_sfm.geometry import image_cam_from_world
from pme_sfm.evaluation.metrics import rotation_error_deg
from pme_sfm.reconstruction.correspondences import Observations
from pme_sfm.reconstruction.triangulation import triangulate_keys
from pme_sfm.scene import Camera, opencv_to_colmap_px

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- mapper options

def incremental_options(joint_noise_px: float, min_num_inliers: int, seed: int, overrides: dict | None):
    """IncrementalPipelineOptions with fixed intrinsics and thresholds scaled by the joint noise."""
    import pycolmap

    o = pycolmap.IncrementalPipelineOptions()
    o.extract_colors = False  # there are no images, only keypoints
    o.random_seed = int(seed)
    # One thread: with several, COLMAP's results vary from run to run (seen: 2.0 to 8.2 deg on a
    # single-instant scene); joint problems are small, so this costs little.
    o.num_threads = 1
    o.min_num_matches = int(min_num_inliers)
    o.multiple_models = True
    o.min_model_size = 2
    o.ba_refine_focal_length = o.ba_refine_principal_point = o.ba_refine_extra_params = False
    o.mapper.abs_pose_refine_focal_length = o.mapper.abs_pose_refine_extra_params = False
    o.mapper.random_seed = int(seed)
    o.mapper.init_max_error = 2.0 * joint_noise_px
    o.mapper.abs_pose_max_error = 4.0 * joint_noise_px
    o.mapper.filter_max_reproj_error = 4.0 * joint_noise_px
    # global BA without the points that add no coverage: the same Shelf model (10393 points, 33911
    # observations) for 8% less mapper CPU
    o.mapper.ba_global_ignore_redundant_points3D = True
    # few people in few frames give fewer than SIFT's 100 initial inliers (and a single instant
    # fewer than COLMAP's 30 for registering a further camera)
    o.mapper.init_min_num_inliers = min(100, int(min_num_inliers))
    o.mapper.abs_pose_min_num_inliers = min(30, int(min_num_inliers))
    o.triangulation.merge_max_reproj_error = 4.0 * joint_noise_px
    o.triangulation.complete_max_reproj_error = 4.0 * joint_noise_px
    o.triangulation.random_seed = int(seed)
    # COLMAP ignores tracks seen by two images only (by default): with a few cameras most joint and
    # background tracks are such (keeping them: pose2sim 2.5 -> 2.0 deg, pizza 5.1 -> 2.0 deg)
    o.triangulation.ignore_two_view_tracks = False
    if overrides:
        o.mergedict(dict(overrides))
    return o


def global_options(joint_noise_px: float, min_num_inliers: int, seed: int, overrides: dict | None):
    """GlobalPipelineOptions (GLOMAP) with fixed intrinsics."""
    import pycolmap

    o = pycolmap.GlobalPipelineOptions()
    o.random_seed = int(seed)
    o.num_threads = 1  # reproducible runs, as for the incremental mapper
    o.min_num_matches = int(min_num_inliers)
    o.min_model_size = 2
    ba = o.mapper.bundle_adjustment
    ba.refine_focal_length = ba.refine_principal_point = ba.refine_extra_params = False
    o.mapper.random_seed = int(seed)
    o.mapper.retriangulation.merge_max_reproj_error = 4.0 * joint_noise_px
    o.mapper.retriangulation.complete_max_reproj_error = 4.0 * joint_noise_px
    if overrides:
        o.mergedict(dict(overrides))
    return o


def run_mapper(database_path: Path, work_dir: Path, mapper: str, options) -> list:
    """Run the mapper; return its models, largest (most registered images) first."""
    import pycolmap

    image_dir = work_dir / "images"  # must exist; stays empty
    image_dir.mkdir(parents=True, exist_ok=True)
    out_dir = work_dir / "mapper"
    out_dir.mkdir(parents=True, exist_ok=True)
    if mapper == "incremental":
        models = pycolmap.incremental_mapping(database_path, image_dir, out_dir, options)
    elif mapper == "global":
        models = pycolmap.global_mapping(database_path, image_dir, out_dir, options)
    else:
        raise ValueError(f"unknown mapper {mapper!r}; use 'incremental' or 'global'")
    recs = list(models.values())
    recs.sort(key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)
    return recs


def map_to_disk(database_path: Path, work_dir: Path, mapper: str, joint_noise_px: float, min_num_inliers: int,
                seed: int, overrides: dict | None, log_level: int) -> list[str]:
    """One mapper run as ``run_mapper``, its models written to ``work_dir/models/<i>`` (largest
    first); returns their folders. Made to run in a child process (``pme_sfm.child_process``)."""
    import pycolmap

    pycolmap.logging.minloglevel = log_level
    make_options = incremental_options if mapper == "incremental" else global_options
    options = make_options(joint_noise_px, min_num_inliers, seed, overrides)
    pycolmap.set_random_seed(seed)
    folders = []
    for i, model in enumerate(run_mapper(database_path, work_dir, mapper, options)):
        folders.append(str(write_colmap_model(model, Path(work_dir) / "models" / str(i))))
    return folders


def map_to_disk_with_usage(*args) -> tuple[list[str], dict]:
    """``map_to_disk(*args)`` and what the child process used: {"cpu_s", "peak_memory_mb"}
    (a forkserver child is not the parent's child, so the parent's rusage does not see it)."""
    from pme_sfm.usage import cpu_seconds, peak_memory_mb

    folders = map_to_disk(*args)
    return folders, {"cpu_s": round(cpu_seconds(), 3), "peak_memory_mb": peak_memory_mb()}


# ----------------------------------------------------------------------------- model clean-up

def point_keys(rec, image_keys: dict[int, np.ndarray]) -> dict[int, int]:
    """{point3D id: packed (frame, person, joint) key} from the first element of each track."""
    out = {}
    for pid, p in rec.points3D.items():
        el = p.track.elements[0]
        out[pid] = int(image_keys[el.image_id][el.point2D_idx])
    return out


def model_joint_points(rec, image_keys: dict[int, np.ndarray], min_track_length: int) -> dict[int, np.ndarray]:
    """{packed (frame, person, joint) key: xyz [3]} of the model's points seen by at least
    ``min_track_length`` images."""
    out = {}
    for pid, key in point_keys(rec, image_keys).items():
        if rec.point3D(pid).track.length() >= min_track_length:
            out[key] = rec.point3D(pid).xyz
    return out


def merge_split_tracks(rec, image_keys: dict[int, np.ndarray]) -> int:
    """Merge 3D points that observe the same (frame, person, joint); returns the number of merges.

    Tracks only grow along matches, which connect equal keys, so two points with one key are one
    joint split by a triangulation threshold; their tracks never share an image.
    """
    groups: dict[int, list[int]] = {}
    for pid, key in point_keys(rec, image_keys).items():
        groups.setdefault(key, []).append(pid)
    merged = 0
    for pids in groups.values():
        keep = pids[0]
        for other in pids[1:]:
            keep = rec.merge_points3D(keep, other)
            merged += 1
    return merged


def bundle_adjust(rec, constant_poses: bool = False, max_num_iterations: int = 100,
                  refine_intrinsics: tuple[bool, bool, bool] = (False, False, False),
                  constant_cameras=None, function_tolerance: float = 0.0,
                  loss_scale_px: float | None = None) -> None:
    """Global BA of every posed image (one thread, reproducible as the mapper).

    ``refine_intrinsics``: (focal length, principal point, extra params) refined; ``constant_cameras``: the
    camera ids whose intrinsics are held (None = all of them); ``constant_poses``: poses held too.
    ``function_tolerance``: Ceres stops once the cost changes by less than this (relative; 0 = run to the
    gradient tolerance, as the mapper's runs); ``loss_scale_px``: a soft-L1 loss of this scale (None = squared).
    """
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length, opts.refine_principal_point, opts.refine_extra_params = refine_intrinsics
    opts.refine_rig_from_world = not constant_poses
    opts.ceres.solver_options.max_num_iterations = int(max_num_iterations)
    opts.ceres.solver_options.function_tolerance = float(function_tolerance)
    if loss_scale_px is not None:
        opts.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
        opts.ceres.loss_function_scale = float(loss_scale_px)
    opts.print_summary = False
    opts.ceres.solver_options.num_threads = 1  # reproducible, as the mapper
    if rec.num_points3D() == 0:
        return
    # The low-level adjuster, not pycolmap.bundle_adjustment(): that one resets COLMAP's log
    # level to INFO (seen with 4.2.1) and floods the terminal.
    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id, image in rec.images.items():
        if image.has_pose:
            cfg.add_image(image_id)
    for camera_id in (rec.cameras if constant_cameras is None else constant_cameras):
        cfg.set_constant_cam_intrinsics(camera_id)
    if not constant_poses:
        cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opts, cfg, rec).solve()


def filter_points(rec, max_reproj_error_px: float, min_track_length: int,
                  image_keys: dict[int, np.ndarray] | None = None) -> dict:
    """Drop observations with large reprojection error, then joint points with tracks shorter than
    ``min_track_length`` and background (SIFT, key < 0) points seen by fewer than two images.

    Joints seen twice keep gross detector outliers (the pycolmap notes: 98 mm vs 7.7 mm mean error),
    while a static background point seen by two cameras is as good as SIFT gets on wide baselines.
    """
    import pycolmap

    om = pycolmap.ObservationManager(rec)
    n_reproj = om.filter_points3D_with_large_reprojection_error(float(max_reproj_error_px),
                                                               set(rec.point3D_ids()))
    keys = point_keys(rec, image_keys) if image_keys is not None else {}
    n_short = 0
    for pid, point in list(rec.points3D.items()):
        length = point.track.length()
        if length < (2 if keys.get(pid, 0) < 0 else int(min_track_length)):
            rec.delete_point3D(pid)
            n_short += length
    rec.update_point_3d_errors()
    return {"filtered_reprojection_observations": int(n_reproj),
            "filtered_short_track_observations": int(n_short)}


def clean_model(rec, image_keys: dict[int, np.ndarray], max_reproj_error_px: float,
                min_track_length: int, constant_poses: bool = False) -> dict:
    """Merge split tracks, bundle-adjust with fixed intrinsics, prune bad points (in place)."""
    stats = {"merged_points": merge_split_tracks(rec, image_keys)}
    bundle_adjust(rec, constant_poses=constant_poses)
    stats.update(filter_points(rec, max_reproj_error_px, min_track_length, image_keys))
    if rec.num_points3D():
        bundle_adjust(rec, constant_poses=constant_poses)
        rec.update_point_3d_errors()
    return stats


@dataclass
class Refinement:
    """Step 5 of ``reconstruct``: the mapper's model cleaned and bundle-adjusted (in place)."""

    cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]]   # registered poses, model units
    stats: dict                                                # report.json "model_cleanup"


def refine_model(rec, image_ids: dict[str, int], image_keys: dict[int, np.ndarray], conf: dict,
                 constant_poses: bool = False) -> Refinement:
    """``clean_model`` with the stage's thresholds; fewer than two cameras left is a ReconstructionError."""
    stats = clean_model(rec, image_keys, conf["max_reproj_error"] * float(conf["joint_noise_px"]),
                        conf["min_track_length"], constant_poses=constant_poses)
    cam_from_world = registered_cam_from_world(rec, image_ids)
    if len(cam_from_world) < 2:
        raise ReconstructionError(f"only {sorted(cam_from_world)} registered; nothing to reconstruct")
    return Refinement(cam_from_world, stats)


# ----------------------------------------------------------------------------- poses

def registered_cam_from_world(rec, image_ids: dict[str, int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{camera: (R, t)} cam_from_world of the registered images."""
    return {name: image_cam_from_world(rec.image(iid)) for name, iid in image_ids.items()
            if rec.exists_image(iid) and rec.image(iid).has_pose}


def two_view_disagreement_deg(cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]], geometries: dict) -> float | None:
    """Median angle (deg) between a model's relative rotations and the pairs' two-view rotations.

    poses: {camera: (R, t)} cam_from_world; geometries: {(cam_a, cam_b): object with ``R`` =
    cam_b_from_cam_a}, e.g. the verified essential matrices. None when no pair has both cameras.
    A depth-reversed model (the near-affine ambiguity of distant people: self-consistent, all
    points in front, 180 deg from the truth) disagrees by about 90 deg, a right one by a few.
    """
    angles = [rotation_error_deg(cam_from_world[b][0] @ cam_from_world[a][0].T, geo.R)
              for (a, b), geo in geometries.items() if a in cam_from_world and b in cam_from_world]
    return float(np.median(angles)) if angles else None


# ----------------------------------------------------------------------------- fixed poses

def model_from_fixed_cameras(cameras: dict[str, Camera], obs: Observations, image_ids: dict[str, int],
                           cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                           min_angle_deg: float, min_track_length: int):
    """A COLMAP model with the given cam_from_world poses and DLT-triangulated joints.

    For the evaluation protocol that fixes cameras to a known calibration (BA then refines points only).
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    for name, cam in cameras.items():
        if name not in cam_from_world:
            continue
        iid = image_ids[name]
        rec.add_camera_with_trivial_rig(cam.to_pycolmap(camera_id=iid))
        im = pycolmap.Image(name=name, camera_id=iid, image_id=iid)
        xy = opencv_to_colmap_px(obs.xy[name])
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(p) for p in xy])
        R, t = cam_from_world[name]
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, float)),
                                                             np.asarray(t, float).reshape(3)))
    allk, X, used, names = triangulate_keys(obs, cameras, cam_from_world, max_error_px, min_angle_deg)
    rows = {c: np.searchsorted(obs.packed(c), allk) for c in names}
    color = np.zeros(3, np.uint8)
    for i in np.flatnonzero(used.sum(1) >= min_track_length):
        track = pycolmap.Track()
        for ci in np.flatnonzero(used[i]):
            track.add_element(image_ids[names[ci]], int(rows[names[ci]][i]))
        rec.add_point3D(X[i], track, color)
    return rec
