"""Camera poses and 3D joints: pycolmap mappers, track clean-up, bundle adjustment, triangulation.

Every pixel threshold is a multiple of the detector's joint noise (``joint_noise_px``): COLMAP's
defaults are tuned for sub-pixel SIFT and fragment tracks of human joints (see the pycolmap notes).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pme_sfm.reconstruction.correspondences import Observations, pack_keys
from pme_sfm.scene import Camera, opencv_to_colmap_px

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- mapper options

def incremental_options(joint_noise_px: float, min_num_inliers: int, seed: int, overrides: dict | None):
    """IncrementalPipelineOptions with fixed intrinsics and thresholds scaled by the joint noise."""
    import pycolmap

    o = pycolmap.IncrementalPipelineOptions()
    o.extract_colors = False  # there are no images, only keypoints
    o.random_seed = int(seed)
    o.min_num_matches = int(min_num_inliers)
    o.multiple_models = True
    o.min_model_size = 2
    o.ba_refine_focal_length = o.ba_refine_principal_point = o.ba_refine_extra_params = False
    o.mapper.abs_pose_refine_focal_length = o.mapper.abs_pose_refine_extra_params = False
    o.mapper.random_seed = int(seed)
    o.mapper.init_max_error = 2.0 * joint_noise_px
    o.mapper.abs_pose_max_error = 4.0 * joint_noise_px
    o.mapper.filter_max_reproj_error = 4.0 * joint_noise_px
    # few people in few frames give fewer than SIFT's 100 initial inliers
    o.mapper.init_min_num_inliers = min(100, max(int(min_num_inliers), 30))
    o.triangulation.merge_max_reproj_error = 4.0 * joint_noise_px
    o.triangulation.complete_max_reproj_error = 4.0 * joint_noise_px
    o.triangulation.random_seed = int(seed)
    if overrides:
        o.mergedict(dict(overrides))
    return o


def global_options(joint_noise_px: float, min_num_inliers: int, seed: int, overrides: dict | None):
    """GlobalPipelineOptions (GLOMAP) with fixed intrinsics."""
    import pycolmap

    o = pycolmap.GlobalPipelineOptions()
    o.random_seed = int(seed)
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


# ----------------------------------------------------------------------------- model clean-up

def point_keys(rec, image_keys: dict[int, np.ndarray]) -> dict[int, int]:
    """{point3D id: packed (frame, person, joint) key} from the first element of each track."""
    out = {}
    for pid, p in rec.points3D.items():
        el = p.track.elements[0]
        out[pid] = int(image_keys[el.image_id][el.point2D_idx])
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


def bundle_adjust(rec, constant_poses: bool = False, max_num_iterations: int = 100) -> None:
    """Global BA with the known intrinsics constant (and the poses too when they are given)."""
    import pycolmap

    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.refine_rig_from_world = not constant_poses
    opts.ceres.solver_options.max_num_iterations = int(max_num_iterations)
    opts.print_summary = False
    if rec.num_points3D() == 0:
        return
    # The low-level adjuster, not pycolmap.bundle_adjustment(): that one resets COLMAP's log
    # level to INFO (seen with 4.2.1) and floods the terminal.
    cfg = pycolmap.BundleAdjustmentConfig()
    for image_id, image in rec.images.items():
        if image.has_pose:
            cfg.add_image(image_id)
    for camera_id in rec.cameras:
        cfg.set_constant_cam_intrinsics(camera_id)
    if not constant_poses:
        cfg.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(opts, cfg, rec).solve()


def filter_points(rec, max_reproj_error_px: float, min_track_length: int) -> dict:
    """Drop observations with large reprojection error, then points with short tracks."""
    import pycolmap

    om = pycolmap.ObservationManager(rec)
    n_reproj = om.filter_points3D_with_large_reprojection_error(float(max_reproj_error_px),
                                                               set(rec.point3D_ids()))
    n_short = om.filter_points3D_with_short_tracks(int(min_track_length))
    rec.update_point_3d_errors()
    return {"filtered_reprojection_observations": int(n_reproj),
            "filtered_short_track_observations": int(n_short)}


def clean_model(rec, image_keys: dict[int, np.ndarray], max_reproj_error_px: float,
                min_track_length: int, constant_poses: bool = False) -> dict:
    """Merge split tracks, bundle-adjust with fixed intrinsics, prune bad points (in place)."""
    stats = {"merged_points": merge_split_tracks(rec, image_keys)}
    bundle_adjust(rec, constant_poses=constant_poses)
    stats.update(filter_points(rec, max_reproj_error_px, min_track_length))
    if rec.num_points3D():
        bundle_adjust(rec, constant_poses=constant_poses)
        rec.update_point_3d_errors()
    return stats


# ----------------------------------------------------------------------------- triangulation

def triangulate_dlt(cam_from_world: np.ndarray, uv: np.ndarray, valid: np.ndarray, focal_px: np.ndarray,
                    max_error_px: float, min_angle_deg: float = 1.0):
    """Robust multi-view DLT for many points at once.

    cam_from_world: [C x 3 x 4]; uv: [N x C x 2] normalised image coordinates; valid: [N x C] bool;
    focal_px: [C] to express errors in pixels. The view with the largest reprojection error is
    dropped while it exceeds ``max_error_px`` and more than two views remain.
    Returns (points [N x 3] with NaN where rejected, views used [N x C] bool, errors [N] mean px).
    """
    P = np.asarray(cam_from_world, float)
    valid = np.asarray(valid, bool).copy()
    n, c = valid.shape
    X = np.full((n, 3), np.nan)
    err = np.zeros((n, c))
    active = np.flatnonzero(valid.sum(1) >= 2)
    while len(active):
        v = valid[active]
        # A X = 0 with rows u P3 - P1 and v P3 - P2 per view; views not used are zero rows
        w = v[..., None].astype(float)
        rows_u = (uv[active, :, 0:1] * P[None, :, 2] - P[None, :, 0]) * w
        rows_v = (uv[active, :, 1:2] * P[None, :, 2] - P[None, :, 1]) * w
        _, _, vt = np.linalg.svd(np.concatenate([rows_u, rows_v], axis=1))
        Xh = vt[:, -1]
        Xt = Xh[:, :3] / Xh[:, 3:4]
        Xc = np.einsum("cij,nj->nci", P[:, :, :3], Xt) + P[None, :, :, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(Xc[..., :2] / Xc[..., 2:3] - uv[active], axis=-1) * focal_px[None]
        e = np.where(Xc[..., 2] > 0, e, 1e9)  # behind a camera: always the worst view
        e = np.where(v, e, -np.inf)
        X[active], err[active] = Xt, np.where(v, e, 0.0)
        worst = np.argmax(e, axis=1)
        bad = (e[np.arange(len(e)), worst] > max_error_px) & (v.sum(1) > 2)
        valid[active[bad], worst[bad]] = False
        active = active[bad]
    nv = valid.sum(1)
    ok = (nv >= 2) & np.all(np.where(valid, err <= max_error_px, True), axis=1)
    # triangulation angle: the widest pair of rays must open by min_angle_deg
    centres = np.stack([-Pc[:, :3].T @ Pc[:, 3] for Pc in P])
    rays = np.nan_to_num(X)[:, None, :] - centres[None]
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True) + 1e-12
    cos = np.einsum("nad,nbd->nab", rays, rays)
    pair = valid[:, :, None] & valid[:, None, :]
    ok &= np.where(pair, cos, 1.0).min(axis=(1, 2)) <= np.cos(np.radians(min_angle_deg))
    X[~ok] = np.nan
    valid[~ok] = False
    mean_err = np.where(ok, np.where(valid, err, 0).sum(1) / np.maximum(nv, 1), np.nan)
    return X, valid, mean_err


def registered_poses(rec, image_ids: dict[str, int]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{camera: (R, t)} cam_from_world of the registered images."""
    out = {}
    for name, iid in image_ids.items():
        if rec.exists_image(iid) and rec.image(iid).has_pose:
            m = rec.image(iid).cam_from_world().matrix()
            out[name] = (m[:, :3].copy(), m[:, 3].copy())
    return out


def gather_views(obs: Observations, cameras: dict[str, Camera], names: list[str]):
    """All keys seen by at least one of ``names``: (packed keys [N], uv normalised [N x C x 2], valid [N x C])."""
    packed = {c: obs.packed(c) for c in names}
    allk = np.unique(np.concatenate([packed[c] for c in names])) if names else np.zeros(0, np.int64)
    uv = np.zeros((len(allk), len(names), 2))
    valid = np.zeros((len(allk), len(names)), bool)
    for ci, c in enumerate(names):
        idx = np.searchsorted(allk, packed[c])
        uv[idx, ci] = cameras[c].undistort_to_normalized(obs.xy[c])
        valid[idx, ci] = True
    return allk, uv, valid


def triangulate_keys(obs: Observations, cameras: dict[str, Camera],
                     poses: dict[str, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                     min_angle_deg: float):
    """DLT-triangulate every key seen by >= 2 posed cameras.

    Returns (packed keys [N], points [N x 3] NaN when rejected, views [N x C] bool, camera names).
    """
    names = [c for c in obs.cameras if c in poses]
    allk, uv, valid = gather_views(obs, cameras, names)
    if len(names) < 2 or len(allk) == 0:
        return allk, np.full((len(allk), 3), np.nan), valid, names
    P = np.stack([np.c_[poses[c][0], poses[c][1]] for c in names])
    focal = np.array([0.5 * (cameras[c].K[0, 0] + cameras[c].K[1, 1]) for c in names])
    X = np.full((len(allk), 3), np.nan)
    used = np.zeros_like(valid)
    chunk = 20000  # bounds the memory of the batched SVD
    for s in range(0, len(allk), chunk):
        X[s:s + chunk], used[s:s + chunk], _ = triangulate_dlt(P, uv[s:s + chunk], valid[s:s + chunk],
                                                               focal, max_error_px, min_angle_deg)
    return allk, X, used, names


# ----------------------------------------------------------------------------- fixed poses

def model_from_fixed_poses(cameras: dict[str, Camera], obs: Observations, image_ids: dict[str, int],
                           poses: dict[str, tuple[np.ndarray, np.ndarray]], max_error_px: float,
                           min_angle_deg: float, min_track_length: int):
    """A COLMAP model with the given cam_from_world poses and DLT-triangulated joints.

    For the evaluation protocol that fixes cameras to a known calibration (BA then refines points only).
    """
    import pycolmap

    rec = pycolmap.Reconstruction()
    for name, cam in cameras.items():
        if name not in poses:
            continue
        iid = image_ids[name]
        rec.add_camera_with_trivial_rig(cam.to_pycolmap(camera_id=iid))
        im = pycolmap.Image(name=name, camera_id=iid, image_id=iid)
        xy = opencv_to_colmap_px(obs.xy[name])
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(p) for p in xy])
        R, t = poses[name]
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(np.asarray(R, float)),
                                                             np.asarray(t, float).reshape(3)))
    allk, X, used, names = triangulate_keys(obs, cameras, poses, max_error_px, min_angle_deg)
    rows = {c: np.searchsorted(obs.packed(c), allk) for c in names}
    color = np.zeros(3, np.uint8)
    for i in np.flatnonzero(used.sum(1) >= min_track_length):
        track = pycolmap.Track()
        for ci in np.flatnonzero(used[i]):
            track.add_element(image_ids[names[ci]], int(rows[names[ci]][i]))
        rec.add_point3D(X[i], track, color)
    return rec
