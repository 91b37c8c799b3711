"""Output files of the reconstruction: skeletons, PLYs, camera frustums, rig and calibration files,
TRC files, and report.json written from the steps' results (``write_outputs``).

Poses are ``cam_from_world`` (R [3 x 3], t [3]) in the output world frame, metres.
Write into a temporary folder (``pme_sfm.atomic.atomic_dir``); nothing here is atomic by itself.
"""
from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from pme_sfm import geometry
from pme_sfm.atomic import write_colmap_model, write_json
from pme_sfm.export.palette import PALETTE, identity_rgb
from pme_sfm.export.ply import mesh_ply, point_cloud_ply
from pme_sfm.reconstruction.database import index_keys, scene_feature_report
from pme_sfm.reconstruction.pairs import failure_reason
from pme_sfm.scene import Camera, Scene, write_skeletons

logger = logging.getLogger(__name__)

def rotation_to_quat_wxyz(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    return [float(w), float(x), float(y), float(z)]


def write_joints_ply(path: Path, skeletons: dict[int, dict[int, np.ndarray]]) -> Path:
    """Every triangulated joint as a PLY vertex coloured by person id (binary PLY)."""
    pts, cols = [], []
    for people in skeletons.values():
        for pid, joints in people.items():
            ok = np.isfinite(joints).all(1)
            pts.append(joints[ok])
            cols.append(np.tile(np.array(identity_rgb(pid), np.uint8), (int(ok.sum()), 1)))
    vertices = np.concatenate(pts) if pts else np.zeros((0, 3))
    colours = np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8)
    rgba = np.c_[colours, np.full(len(colours), 255, np.uint8)]
    Path(path).write_bytes(point_cloud_ply(vertices, rgba))
    return Path(path)


FRUSTUM_FACES = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 3, 2], [1, 4, 3]])  # of frustum_vertices


def write_cameras_ply(path: Path, cameras: dict[str, Camera], cam_from_world: dict, depth_m: float) -> Path:
    """Camera frustums as one triangle mesh (binary PLY), one colour per camera."""
    verts, faces, cols = [], [], []
    for i, (name, (R, t)) in enumerate(cam_from_world.items()):
        v, f = geometry.frustum_vertices(cameras[name], R, t, depth_m), FRUSTUM_FACES
        faces.append(f + 5 * i)
        verts.append(v)
        cols.append(np.repeat(np.r_[PALETTE[i % len(PALETTE)], 255][None], len(f), axis=0))
    Path(path).write_bytes(mesh_ply(np.concatenate(verts), np.concatenate(faces),
                                    np.concatenate(cols).astype(np.uint8)))
    return Path(path)


def rig_config(cam_from_world: dict, ref_camera: str) -> list[dict]:
    """All static cameras as one COLMAP rig (``pycolmap.read_rig_config`` format).

    cam_from_rig = cam_from_world * world_from_ref: the rig frame is the reference camera's.
    ``image_prefix`` is ``<camera>/``, matching image folders ``images/<camera>/<frame>.jpg``.
    """
    R_ref, t_ref = (np.asarray(a, float) for a in cam_from_world[ref_camera])
    cams = []
    for name, (R, t) in cam_from_world.items():
        entry = {"image_prefix": f"{name}/"}
        if name == ref_camera:
            entry["ref_sensor"] = True
        else:
            R_rel = np.asarray(R) @ R_ref.T
            t_rel = np.asarray(t).reshape(3) - R_rel @ t_ref
            entry["cam_from_rig_rotation"] = rotation_to_quat_wxyz(R_rel)
            entry["cam_from_rig_translation"] = [float(v) for v in t_rel]
        cams.append(entry)
    return [{"cameras": cams}]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[ " + ", ".join(_toml_value(x) for x in v) + ",]"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def calibration_toml(cameras: dict[str, Camera], cam_from_world: dict, metadata: dict) -> str:
    """aniposelib / Pose2Sim calibration: ``[cam_N]`` name, size, matrix, distortions, rotation
    (Rodrigues, world->camera), translation (metres), fisheye; then ``[metadata]``.

    Intrinsics in OpenCV pixels (top-left pixel centre = 0, 0), as both tools use them.
    """
    import cv2

    lines = []
    for i, (name, (R, t)) in enumerate(cam_from_world.items()):
        cam = cameras[name]
        rvec, _ = cv2.Rodrigues(np.asarray(R, float))
        fields = {"name": name, "size": [int(cam.width), int(cam.height)],
                  "matrix": cam.K.tolist(), "distortions": cam.dist_coeffs.tolist(),
                  "rotation": rvec.ravel().tolist(), "translation": np.asarray(t, float).ravel().tolist(),
                  "fisheye": cam.model == "OPENCV_FISHEYE"}
        lines.append(f"[cam_{i}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in fields.items()]
        lines.append("")
    lines.append("[metadata]")
    lines += [f"{k} = {_toml_value(v)}" for k, v in metadata.items()]
    return "\n".join(lines) + "\n"


def write_keypoints_index(path: Path, keys: dict[str, np.ndarray]) -> Path:
    """``keypoints_index.npz``: per camera name an int64 [N x 3] (frame, person id, joint); row i =
    keypoint / point2D_idx i of the image of that name; ``cameras`` = names in image-id order."""
    arrays = {f"keys_{name}": np.asarray(k, np.int64) for name, k in keys.items()}
    with open(path, "wb") as f:
        np.savez(f, cameras=np.array(list(keys)), **arrays)
    return Path(path)


# OpenSim's markers are y up; the floor frame is z up: x stays, y <- z, z <- -y (a rotation).
YUP_FROM_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def trc_text(name: str, frames: np.ndarray, joints: np.ndarray, marker_names: list[str], fps: float,
             rotation: np.ndarray | None = None) -> str:
    """One person as a TRC marker file (OpenSim / Pose2Sim), tab-separated, metres.

    frames: [F] consecutive scene frame indices; joints: [F x M x 3] (NaN = not seen, written
    ``NaN`` so that readers which split on whitespace keep the columns). Frame# is the scene frame
    + 1 (TRC counts from 1) and Time = scene frame / fps, so times match the videos. ``rotation``
    [3 x 3] is applied to every point first (e.g. ``YUP_FROM_ZUP``).
    """
    frames = np.asarray(frames, int)
    joints = np.asarray(joints, float)
    if joints.ndim != 3 or joints.shape[1:] != (len(marker_names), 3) or len(joints) != len(frames):
        raise ValueError(f"{joints.shape=} but expected ({len(frames)}, {len(marker_names)}, 3)")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps!r}")
    if rotation is not None:
        joints = joints @ np.asarray(rotation, float).T
    n, m = len(frames), len(marker_names)
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{fps:g}\t{fps:g}\t{n}\t{m}\tm\t{fps:g}\t{int(frames[0]) + 1 if n else 1}\t{n}",
             "\t".join(["Frame#", "Time"] + [f"{marker}\t\t" for marker in marker_names]).rstrip("\t"),
             "\t".join(["", ""] + [f"X{i}\tY{i}\tZ{i}" for i in range(1, m + 1)]),
             ""]
    for f, pts in zip(frames, joints):
        cells = [f"{v:.6f}" if math.isfinite(v) else "NaN" for v in pts.ravel().tolist()]
        lines.append("\t".join([str(int(f) + 1), f"{f / fps:.6f}"] + cells))
    return "\n".join(lines) + "\n"


# TRC marker names: the COCO-17 joints as Pose2Sim's COCO_17 marker set calls them, then its two
# virtual markers, Hip (mid-hips) and Neck (mid-shoulders), so Pose2Sim's OpenSim models find them.
TRC_MARKERS = ("Nose", "LEye", "REye", "LEar", "REar", "LShoulder", "RShoulder", "LElbow", "RElbow",
               "LWrist", "RWrist", "LHip", "RHip", "LKnee", "RKnee", "LAnkle", "RAnkle", "Hip", "Neck")


def trc_markers(joints: np.ndarray) -> np.ndarray:
    """COCO-17 joints [... x 17 x 3] -> the ``TRC_MARKERS`` [... x 19 x 3] (NaN propagates)."""
    from pme_sfm.skeleton import JOINT_INDEX as J

    joints = np.asarray(joints, float)
    hip = 0.5 * (joints[..., J["l_hip"], :] + joints[..., J["r_hip"], :])
    neck = 0.5 * (joints[..., J["l_shoulder"], :] + joints[..., J["r_shoulder"], :])
    return np.concatenate([joints, hip[..., None, :], neck[..., None, :]], axis=-2)


def write_trc_files(folder: Path, skeletons: dict[int, dict[int, np.ndarray]], fps: float,
                    rotation: np.ndarray | None = None) -> list[Path]:
    """``folder/person_<id>.trc`` for each person (COCO-17 skeletons as ``TRC_MARKERS``): every
    frame from their first to their last appearance (frames where they are not seen are all NaN).
    Returns the files written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    seen: dict[int, list[int]] = {}
    for f, people in skeletons.items():
        for pid in people:
            seen.setdefault(int(pid), []).append(int(f))
    paths = []
    for pid, person_frames in sorted(seen.items()):
        frames = np.arange(min(person_frames), max(person_frames) + 1)
        joints = np.full((len(frames), 17, 3), np.nan)
        for k, f in enumerate(frames):
            person = skeletons.get(int(f), {}).get(pid)
            if person is not None:
                joints[k] = person
        path = folder / f"person_{pid}.trc"
        path.write_text(trc_text(path.name, frames, trc_markers(joints), list(TRC_MARKERS), fps, rotation))
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------- the stage's outputs (step 8)

def scene_extent_m(cam_from_world) -> float:
    centres = np.stack([geometry.camera_center(R, t) for R, t in cam_from_world.values()])
    return float(np.linalg.norm(centres.max(0) - centres.min(0)))


DEFAULT_FPS = 30.0


def trc_settings(scene: Scene, fps: float | None, world_frame: str) -> dict:
    """Frame rate and axes of the TRC files: ``fps``, else the videos' rate (when they agree), else
    30; y up when the world frame is the floor's (OpenSim's convention), else the world frame as is."""
    source = "option"
    if fps is None:
        from pme_sfm.detect.media import open_media

        rates = set()
        for cam in scene.camera_names:
            path = scene.media(cam)
            if path is not None and path.is_file():
                rate = open_media(path).info().fps
                if rate:
                    rates.add(round(float(rate), 3))
        if len(rates) == 1:
            fps, source = rates.pop(), "videos"
        else:
            fps, source = DEFAULT_FPS, "default (no single video frame rate; set --fps)"
            logger.info("TRC files at %g fps: %s", fps, "the videos' rates differ" if rates else "no videos")
    axes = "y up (floor frame, z up, turned to y up)" if world_frame == "floor" else f"as the world frame ({world_frame})"
    return {"fps": float(fps), "fps_source": source, "axes": axes}


def report_of(scene: Scene, conf: dict, corr, pairs, db, mapped, refined, people, world, trc: dict,
              timings: dict) -> dict:
    """report.json, written from the steps' results (``reconstruct.run_reconstruction``)."""
    model, cam_from_world = mapped.model, world.cam_from_world
    not_registered = {c: failure_reason(c, pairs.diagnostics[c], corr.shared, conf, mapped.other_models)
                      for c in scene.camera_names if c not in cam_from_world}
    for c, why in not_registered.items():
        logger.warning("camera %s not registered: %s", c, why)
    subset, geometries = corr.mapping_frames, pairs.geometries
    return {
        "cameras_registered": [c for c in scene.camera_names if c in cam_from_world],
        "cameras_not_registered": not_registered,
        "mapper": "fixed_cam_from_world" if mapped.fixed else conf["mapper"],
        "mapper_runs": mapped.runs,
        "mapper_run_kept": None if mapped.kept is None else mapped.kept["seed"],
        "mean_reprojection_error_px": float(model.compute_mean_reprojection_error()),
        "num_points3D": int(model.num_points3D()),
        "mean_track_length": float(model.compute_mean_track_length()) if model.num_points3D() else 0.0,
        "num_keypoints": {c: int(len(corr.observations.keys[c])) for c in corr.observations.cameras},
        "mapping_frames": {"rule": "every frame" if subset is None else
                           f"{len(subset)} frames evenly spread (max_mapping_frames)",
                           "frames": None if subset is None else [int(f) for f in subset]},
        "pairs": {f"{a}-{b}": {"matches": int(len(m)),
                               "inliers": int(geometries[(a, b)].inliers.sum()) if (a, b) in geometries else 0}
                  for (a, b), m in corr.raw_matches.items()},
        "cameras": pairs.diagnostics,
        "scale_factor": float(world.scale_factor),
        "scale": world.scale_info,
        "frame": world.frame_info,
        "model_cleanup": refined.stats,
        "skeletons": {"num_frames": len(world.skeletons), **people.stats},
        "trc": trc,
        "timings_s": timings,
        "scene_features": scene_feature_report(model, db.image_ids, db.scene_rows, db.matches, db.geometries),
    }


def write_outputs(res, cameras: dict[str, Camera], out: Path, text: bool = False) -> None:
    """Every output file of the stage into ``out`` (a temporary folder). ``res``: a
    ``reconstruct.Reconstruction``, whose world frame, origin camera and TRC settings decide."""
    from pme_sfm.export import pointcloud  # open3d, imported when needed

    tic = time.perf_counter()
    write_colmap_model(res.model, out / "sparse" / "0")
    if text:
        write_colmap_model(res.model, out / "sparse" / "0_text", text=True)
    write_keypoints_index(out / "keypoints_index.npz", index_keys(res.observations.keys, res.scene_rows))
    write_skeletons(out / "skeletons.jsonl", res.skeletons)
    write_joints_ply(out / "joints.ply", res.skeletons)
    depth = max(0.05, 0.1 * scene_extent_m(res.cam_from_world))
    write_cameras_ply(out / "cameras.ply", cameras, res.cam_from_world, depth_m=depth)
    pointcloud.write_reconstruction_views(out, res.model, res.skeletons, cameras, res.cam_from_world,
                                          res.scene_rows, frustum_size_m=depth)
    ref = res.origin_camera or next(iter(res.cam_from_world))
    write_json(out / "rig.json", rig_config(res.cam_from_world, ref), indent=2)
    meta = {"adjusted": False, "error": res.report["mean_reprojection_error_px"], "units": "metres",
            "source": "pme_sfm reconstruct"}
    (out / "cameras.toml").write_text(calibration_toml(cameras, res.cam_from_world, meta))
    rotation = YUP_FROM_ZUP if res.world_frame == "floor" else None
    write_trc_files(out / "trc", res.skeletons, res.trc_fps, rotation)
    res.report["timings_s"]["export_s"] = round(time.perf_counter() - tic, 3)
    write_json(out / "report.json", res.report, indent=1)
