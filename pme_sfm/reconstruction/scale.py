"""Metric scale and the world frame of a reconstruction (no I/O).

A transform here is a ``geometry.Similarity`` ``X_new = scale * R @ X + t`` (new_from_old), the
convention of ``pycolmap.Sim3d`` and ``Reconstruction.transform``.
"""
from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import numpy as np

from pme_sfm import skeleton
from pme_sfm.errors import ReconstructionError
from pme_sfm.geometry import Similarity, camera_center
from pme_sfm.reconstruction import mapping

logger = logging.getLogger(__name__)


def stack_people(skeletons: dict[int, dict[int, np.ndarray]]) -> np.ndarray:
    """{frame: {id: [17 x 3]}} -> [K x 17 x 3] (NaN = missing)."""
    people = [j for per in skeletons.values() for j in per.values()]
    return np.stack(people) if people else np.zeros((0, skeleton.NUM_JOINTS, 3))


def lower_leg_lengths(skeletons: dict[int, dict[int, np.ndarray]]) -> np.ndarray:
    """All finite knee-ankle distances [M] (both legs, every person and frame)."""
    people = stack_people(skeletons)
    if len(people) == 0:
        return np.zeros(0)
    lengths = np.concatenate([np.linalg.norm(people[:, k] - people[:, a], axis=1)
                              for k, a in skeleton.LOWER_LEGS])
    return lengths[np.isfinite(lengths)]


def scale_from_lower_legs(skeletons, lower_leg_m: float = 0.43, min_count: int = 3) -> tuple[float, dict]:
    """Factor that makes the median lower leg ``lower_leg_m`` long (the paper's rule)."""
    lengths = lower_leg_lengths(skeletons)
    if len(lengths) < min_count:
        raise ValueError(f"only {len(lengths)} lower legs (knee and ankle) were triangulated; "
                         f"at least {min_count} are needed for the metric scale (or give a camera distance)")
    if len(lengths) < 10:
        logger.warning("metric scale from only %d lower legs: expect an error of 10%% or more "
                       "(a known camera distance, --camera-distance, is better here)", len(lengths))
    med = float(np.median(lengths))
    return lower_leg_m / med, {"method": "lower_leg", "lower_leg_m": lower_leg_m,
                               "median_lower_leg_model_units": med, "num_lower_legs": int(len(lengths))}


# Leg segments as fractions of stature (Drillis & Contini 1966, tabulated by Winter): knee-ankle
# 0.246 H, hip-knee 0.245 H. The two long bones whose 2D joints detectors place most consistently.
LEG_BONES_STATURE_FRACTION = ((skeleton.LOWER_LEGS, 0.246), (skeleton.THIGHS, 0.245))


def _vector_lengths(d: np.ndarray) -> np.ndarray:
    """[N] lengths of the rows of d [N x 3], each the dot product ``np.linalg.norm`` takes of one
    vector (bit for bit; its ``axis=`` form sums otherwise and differs in the last digit)."""
    return np.sqrt((d[:, None, :] @ d[:, :, None])[:, 0, 0])


def person_statures(skeletons, min_measures: int = 10) -> dict[int, float]:
    """{person id: stature estimate} in model units, from the person's legs.

    Per person, the median knee-ankle and the median hip-knee length (both sides, all frames) are
    divided by their stature fractions and averaged. People with fewer than ``min_measures`` leg
    lengths (fragments, short-lived ids) are left out, unless no one has that many (one instant).
    People in the order they first appear.
    """
    joints: dict[int, list[np.ndarray]] = {}
    for people in skeletons.values():
        for pid, j in people.items():
            joints.setdefault(pid, []).append(j)
    lengths: dict[int, dict[int, np.ndarray]] = {}
    for pid, per_frame in joints.items():
        J = np.asarray(per_frame, float)                                  # [F x 17 x 3]
        for b, (pairs, _) in enumerate(LEG_BONES_STATURE_FRACTION):
            d = np.concatenate([_vector_lengths(J[:, a] - J[:, c]) for a, c in pairs])
            if np.isfinite(d).any():
                lengths.setdefault(pid, {})[b] = d[np.isfinite(d)]
    counts = {pid: sum(len(v) for v in per.values()) for pid, per in lengths.items()}
    keep = [p for p, n in counts.items() if n >= min_measures] or list(counts)
    return {pid: float(np.mean([np.median(v) / LEG_BONES_STATURE_FRACTION[b][1]
                                for b, v in lengths[pid].items()])) for pid in keep}


def scale_from_statures(skeletons, stature_m: float = 1.75, min_measures: int = 10) -> tuple[float, dict]:
    """Factor that makes the median person ``stature_m`` tall, statures from the legs
    (``person_statures``). Two bones per person instead of one and every person weighted alike
    make it steadier than the lower legs alone (README, "Cameras and 3D people")."""
    statures = person_statures(skeletons, min_measures)
    if not statures:
        raise ValueError("no person has a triangulated lower leg or thigh (knee with ankle or hip); "
                         "cannot fix the metric scale (give a camera distance instead)")
    num = sum(1 for people in skeletons.values() for _ in people)
    if num < 10:
        logger.warning("metric scale from the legs of people at only %d instants: expect an error of 10%% "
                       "or more (a known camera distance, --camera-distance, is better here)", num)
    med = float(np.median(list(statures.values())))
    return stature_m / med, {"method": "stature_from_legs", "stature_m": stature_m,
                             "median_stature_model_units": med, "num_people": len(statures),
                             "person_statures_model_units": {str(p): round(v, 5) for p, v in statures.items()}}


def scale_from_camera_distance(cam_from_world, cam_a: str, cam_b: str, metres: float) -> tuple[float, dict]:
    """Factor that puts cameras ``cam_a`` and ``cam_b`` ``metres`` apart."""
    for c in (cam_a, cam_b):
        if c not in cam_from_world:
            raise ValueError(f"camera {c!r} of the camera distance is not registered "
                             f"(registered: {sorted(cam_from_world)})")
    d = float(np.linalg.norm(camera_center(*cam_from_world[cam_a]) - camera_center(*cam_from_world[cam_b])))
    if d <= 0:
        raise ValueError(f"cameras {cam_a} and {cam_b} have the same centre")
    return metres / d, {"method": "camera_distance", "cameras": [cam_a, cam_b], "metres": metres,
                        "distance_model_units": d}


def camera_origin_frame(R: np.ndarray, t: np.ndarray, scale: float) -> Similarity:
    """World = the camera's frame (x right, y down, z forward), in metres."""
    return Similarity(scale, R, scale * np.asarray(t).reshape(3))


def floor_frame(skeletons, origin_pose, scale: float, ankle_height_m: float = 0.08) -> tuple[Similarity, dict]:
    """Gravity-aligned world: z up, floor at z = 0, x along the origin camera's x on the floor.

    Up is opposite of the mean hips-to-ankles direction; when the ankles span a plane (people walk
    around) a plane fit to them refines it. The floor is ``ankle_height_m`` below the low ankles.
    skeletons must be in the model frame (``scale`` converts model units to metres).
    """
    people = stack_people(skeletons)
    if len(people) == 0:
        raise ValueError("no triangulated people for the floor")
    with warnings.catch_warnings():  # a person without both hips (or ankles) is NaN here, dropped below
        warnings.simplefilter("ignore", RuntimeWarning)
        hips = np.nanmean(people[:, [skeleton.JOINT_INDEX["l_hip"], skeleton.JOINT_INDEX["r_hip"]]], axis=1)
        ankles_mid = np.nanmean(people[:, list(skeleton.ANKLES)], axis=1)
    down = ankles_mid - hips
    down = down[np.isfinite(down).all(1)]
    if len(down) < 5:
        raise ValueError(f"only {len(down)} people with hips and ankles; cannot tell the floor")
    down /= np.linalg.norm(down, axis=1, keepdims=True)
    up = -np.mean(down, axis=0)
    up /= np.linalg.norm(up)
    ankles = people[:, list(skeleton.ANKLES)].reshape(-1, 3)
    ankles = ankles[np.isfinite(ankles).all(1)]
    info = {"up_from": "hips_to_ankles", "num_ankles": int(len(ankles))}
    if len(ankles) >= 20:
        centred = ankles - np.median(ankles, axis=0)
        _, sv, vt = np.linalg.svd(centred, full_matrices=False)
        normal = vt[2] * np.sign(vt[2] @ up)
        # a plane only when the ankles spread in two directions, and it agrees with the body's up
        if sv[1] > 3 * sv[2] and normal @ up > np.cos(np.radians(20)):
            up, info["up_from"] = normal, "ankle_plane"
    info["up_angle_to_hips_ankles_deg"] = float(np.degrees(np.arccos(np.clip(-np.mean(down, 0) @ up /
                                                                              np.linalg.norm(np.mean(down, 0)), -1, 1))))
    heights = ankles @ up
    floor_h = float(np.percentile(heights, 10)) - ankle_height_m / scale
    R_o, t_o = origin_pose
    x_cam = R_o[0]  # the origin camera's x axis in world coordinates
    x = x_cam - (x_cam @ up) * up
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(up, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(up, x)
    R = np.stack([x, y, up])  # rows: new axes in old coordinates
    c = camera_center(R_o, t_o)
    origin = c - (c @ up - floor_h) * up  # the origin camera's foot point on the floor
    t = -scale * R @ origin
    return Similarity(scale, R, t), info


# ----------------------------------------------------------------------------- the stage's step

@dataclass
class WorldFrame:
    """Step 7 of ``reconstruct``: the output world frame, in metres (the model is transformed to it)."""

    world_from_model: Similarity
    scale_factor: float                               # metres per model unit
    scale_info: dict                                  # how the scale was found (report.json "scale")
    world_frame: str                                  # "camera", "floor" or "fixed_cam_from_world"
    origin_camera: str | None                         # the camera at the origin (None with fixed poses)
    frame_info: dict                                  # report.json "frame"
    cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]]  # registered poses in the world frame
    skeletons: dict[int, dict[int, np.ndarray]]       # {frame: {id: [17 x 3]}} in the world frame


def metric_scale(skeletons, cam_from_world, conf: dict) -> tuple[float, dict]:
    """Metres per model unit from ``camera_distance``, else ``lower_leg_m``, else ``stature_m``."""
    try:
        if conf["camera_distance"] is not None:
            a, b, metres = conf["camera_distance"]
            return scale_from_camera_distance(cam_from_world, a, b, float(metres))
        if conf["lower_leg_m"] is not None:
            return scale_from_lower_legs(skeletons, float(conf["lower_leg_m"]))
        return scale_from_statures(skeletons, float(conf["stature_m"]))
    except ValueError as e:
        raise ReconstructionError(f"metric scale: {e}") from None


def metric_world_frame(model, image_ids: dict[str, int], cam_from_world, skeletons, camera_names: list[str],
                       conf: dict) -> WorldFrame:
    """Scale and move the model (in place), the poses and skeletons into the chosen world frame.
    Fixed poses are already metric, in their own world: nothing moves."""
    origin = conf["origin_camera"] or next(c for c in camera_names if c in cam_from_world)
    if origin not in cam_from_world:
        raise ReconstructionError(f"origin camera {origin} did not register (registered: {sorted(cam_from_world)})")
    if conf["fixed_cam_from_world"]:
        return WorldFrame(Similarity(), 1.0, {"method": "fixed_cam_from_world"}, "fixed_cam_from_world", None,
                          {"world_frame": "fixed_cam_from_world"}, cam_from_world, skeletons)
    factor, scale_info = metric_scale(skeletons, cam_from_world, conf)
    frame_info = {"world_frame": conf["world_frame"], "origin_camera": origin}
    if conf["world_frame"] == "floor":
        try:
            sim, info = floor_frame(skeletons, cam_from_world[origin], factor, conf["ankle_height_m"])
            frame_info.update(info)
        except ValueError as e:
            raise ReconstructionError(f"floor frame: {e}") from None
    else:
        sim = camera_origin_frame(*cam_from_world[origin], factor)
    model.transform(sim.to_pycolmap())
    skeletons = {f: {p: sim.apply(j) for p, j in people.items()} for f, people in skeletons.items()}
    return WorldFrame(sim, factor, scale_info, conf["world_frame"], origin, frame_info,
                      mapping.registered_cam_from_world(model, image_ids), skeletons)
