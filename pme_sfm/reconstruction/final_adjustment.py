"""Step 5b of ``reconstruct``: a final bundle adjustment over more frames than the mapper saw (no I/O).

The mapper works on ``max_mapping_frames`` frames (100) of a long recording: its cost grows with every frame's
joints. Which frames it sees then moves the cameras by a few hundredths of a degree (0.038 deg between the
3,000 and the 30,000-frame runs of one synthetic scene, docs/scale.md). This step starts from the mapper's
cameras, DLT-triangulates the joints of ``final_ba_frames`` frames (evenly spread over the frames with people
in two or more cameras, like the mapping frames) with them, and bundle-adjusts cameras and points together,
intrinsics fixed, with a soft-L1 loss (the DLT has dropped views beyond ``triangulation_max_error``). The
mapper's model then keeps its points, re-adjusted to the final cameras (poses held). When the mapper refined the
intrinsics (the first pass of ``run --intrinsics``) the step is skipped. Recordings whose frames the mapper saw all
(at most ``max_mapping_frames``) skip it: their model already is that adjustment.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from pme_sfm.evaluation.camera_metrics import relative_rotation_change_deg
from pme_sfm.reconstruction import mapping
from pme_sfm.reconstruction.correspondences import Observations

logger = logging.getLogger(__name__)

FUNCTION_TOLERANCE = 1e-6  # Ceres' default; relative cost change per iteration at which the adjustment stops


def final_adjustment(scene, corr, db, mapped, refined, conf: dict) -> None:
    """Adjust the cameras over ``corr.adjustment_observations`` when there are any (``refined`` and
    ``mapped.model`` in place; the figures go to report.json "model_cleanup"["final_bundle_adjustment"])."""
    if corr.adjustment_observations is None or mapped.fixed:
        return
    if intrinsics_refined(mapped.model, scene.cameras, db.image_ids):  # run --intrinsics' first pass
        refined.stats["final_bundle_adjustment"] = {"skipped": "the mapper refined the intrinsics"}
        return
    refined.cam_from_world, refined.stats["final_bundle_adjustment"] = adjust_cameras(
        scene.cameras, corr.adjustment_observations, db.image_ids, mapped.model, refined.cam_from_world, conf)


def adjust_cameras(cameras: dict, obs: Observations, image_ids: dict[str, int], model, cam_from_world: dict,
                   conf: dict) -> tuple[dict, dict]:
    """(cam_from_world after the adjustment, report.json figures); ``model`` (the mapper's) gets the new
    poses and its points adjusted to them."""
    tic = time.perf_counter()
    noise = float(conf["joint_noise_px"])
    rec = mapping.model_from_fixed_cameras(cameras, obs, image_ids, cam_from_world,
                                           conf["triangulation_max_error"] * noise, conf["min_tri_angle_deg"],
                                           conf["min_track_length"])
    num_points = int(rec.num_points3D())
    # from a start near the optimum: stop once the cost changes by < 1e-6 (the mapper's runs go on to the
    # gradient tolerance), with a soft-L1 loss instead of pruning and adjusting twice
    mapping.bundle_adjust(rec, function_tolerance=FUNCTION_TOLERANCE, loss_scale_px=noise)
    adjusted = mapping.registered_cam_from_world(rec, image_ids)
    set_poses(model, image_ids, adjusted)
    mapping.bundle_adjust(model, constant_poses=True, function_tolerance=FUNCTION_TOLERANCE)
    model.update_point_3d_errors()
    change = relative_rotation_change_deg(adjusted, cam_from_world)
    frames = int(len(np.unique(np.concatenate([k[:, 0] for k in obs.keys.values()]))))
    stats = {"frames": frames,
             "rule": f"{frames} frames evenly spread over those with people in two or more cameras "
                     f"(final_ba_frames {conf['final_ba_frames']}), from the mapper's cameras",
             "points3D": num_points, "observations": int(sum(p.track.length() for p in rec.points3D.values())),
             "largest_relative_rotation_change_deg": round(float(change), 5),
             "seconds": round(time.perf_counter() - tic, 3)}
    logger.info("final bundle adjustment over %d frames (%d points): relative rotations moved by %.4f deg at "
                "most, %.1f s", stats["frames"], num_points, change, stats["seconds"])
    return adjusted, stats


def intrinsics_refined(model, cameras: dict, image_ids: dict[str, int]) -> bool:
    """True when a registered camera's intrinsics in ``model`` are not the scene's (the mapper refined them):
    the adjustment's model is built from the scene's."""
    for name, iid in image_ids.items():
        if model.exists_image(iid) and model.image(iid).has_pose:
            fitted = np.asarray(model.camera(model.image(iid).camera_id).params, float)
            if not np.allclose(fitted, np.asarray(cameras[name].to_pycolmap(camera_id=iid).params, float)):
                return True
    return False


def set_poses(model, image_ids: dict[str, int], cam_from_world: dict) -> None:
    """Give the model's registered images these cam_from_world poses (trivial rigs: frame pose = image pose)."""
    import pycolmap

    for name, (R, t) in cam_from_world.items():
        image = model.image(image_ids[name])
        model.frame(image.frame_id).rig_from_world = pycolmap.Rigid3d(
            pycolmap.Rotation3d(np.asarray(R, float)), np.asarray(t, float).reshape(3))
