"""CMU Panoptic: the real camera rig of a sequence and its GT 3D people -> 2D observations.

Source folder (``../shared/data/panoptic/160906_band1``):
- ``calibration_<seq>.json``: ``cameras[]`` with ``name`` ("00_03" = HD panel 0 camera 3), ``type``
  ("hd", "vga", "kinect-color"), ``resolution`` [w, h], ``K``, ``distCoef`` [k1, k2, p1, p2, k3],
  ``R`` (world->camera), ``t`` (centimetres).
- ``hdPose3d_stage1_coco19/body3DScene_<frame>.json``: ``bodies[]`` with ``id`` and ``joints19``
  (19 x (x, y, z cm, confidence), PANOPTIC19 order; confidence -1 = missing).

There are no images here, so the converter *projects* the GT people into the chosen HD cameras
to make the 2D observations (COCO-17, optional Gaussian pixel noise, entries shuffled per
camera and frame with the seed so that entry order carries no identity). Scene cameras keep the
Panoptic names ("00_03"); frame indices are the file's (e.g. 168, 169); gt/ holds the cameras
(metres), COCO-17 joints3d (metres, NaN = missing) and the identity of every entry.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm import skeleton
from pme_sfm.geometry import camera_center
from pme_sfm.datasets import project_world, write_scene_folder
from pme_sfm.errors import InputError
from pme_sfm.options import FRACTION, ListOf, Number, OneOf, TEXT, merge_options
from pme_sfm.scene import Camera, GroundTruth, PoseFrame, frame_index_from_name, load_json

logger = logging.getLogger(__name__)

CM_PER_M = 100.0

default_conf = {
    "cameras": None,          # list of HD camera names ("00_03", ...); None = spread_cameras(num_cameras)
    "num_cameras": 5,         # HD cameras picked evenly around the dome when "cameras" is None
    "noise_px": 0.0,          # std of Gaussian noise added to the projected joints (pixels)
    "seed": 0,                # noise and entry shuffling
    "min_confidence": 0.1,    # GT joints below this Panoptic confidence are missing
    "min_visible_joints": 5,  # a person enters a camera's observations with at least this many joints
    # OPENCV drops Panoptic's k3 (it has 4 distortion terms); FULL_OPENCV keeps it. The 2D
    # observations are projected with the model written, so the scene is consistent either way.
    "camera_model": "OPENCV",
}
option_constraints = {
    "cameras": (ListOf(TEXT, min_length=2), None), "num_cameras": Number(2, 31, integer=True),
    "noise_px": Number(0, 1000), "seed": Number(0, 2**31 - 1, integer=True), "min_confidence": FRACTION,
    "min_visible_joints": Number(1, 17, integer=True), "camera_model": OneOf(("OPENCV", "FULL_OPENCV"))}


@dataclass
class PanopticCamera:
    camera: Camera
    R: np.ndarray  # world->camera [3 x 3]
    t_m: np.ndarray  # [3] metres
    type: str


def _camera_from_entry(entry: dict, model: str) -> Camera:
    K = np.array(entry["K"], float).reshape(3, 3)
    dist = np.array(entry["distCoef"], float).reshape(-1)
    if len(dist) != 5:
        raise ValueError(f"distCoef has {len(dist)} values, expected 5 (k1, k2, p1, p2, k3)")
    width, height = (int(v) for v in entry["resolution"])
    k1, k2, p1, p2, k3 = dist
    params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2], k1, k2, p1, p2]
    if model == "FULL_OPENCV":
        params += [k3, 0.0, 0.0, 0.0]
    elif model != "OPENCV":
        raise ValueError(f"camera_model must be OPENCV or FULL_OPENCV, got {model!r}")
    return Camera(str(entry["name"]), model, width, height, params)


def read_calibration(path: str | Path, camera_model: str = "OPENCV",
                     types: tuple[str, ...] = ("hd",)) -> dict[str, PanopticCamera]:
    """``calibration_<seq>.json`` -> {name: PanopticCamera} for the cameras of ``types``."""
    path = Path(path)
    data = load_json(path, "a Panoptic calibration_<sequence>.json")
    try:
        entries = data["cameras"]
    except (KeyError, TypeError) as e:
        raise InputError(f"{path}: expected {{\"cameras\": [...]}} ({e})") from None
    out = {}
    for i, entry in enumerate(entries):
        try:
            if entry["type"] not in types:
                continue
            cam = _camera_from_entry(entry, camera_model)
            R = np.array(entry["R"], float).reshape(3, 3)
            t = np.array(entry["t"], float).reshape(3) / CM_PER_M
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{path}: camera {i}: expected name, type, resolution, K, distCoef, R, t "
                             f"({e})") from None
        out[cam.name] = PanopticCamera(cam, R, t, entry["type"])
    if not out:
        raise InputError(f"{path}: no cameras of type {types}")
    return out


def read_bodies(path: str | Path, min_confidence: float = 0.1) -> dict[int, np.ndarray]:
    """``body3DScene_*.json`` -> {body id: [19 x 3] metres, PANOPTIC19, NaN below min_confidence}."""
    path = Path(path)
    data = load_json(path, "a Panoptic body3DScene_<frame>.json")
    try:
        bodies = data["bodies"]
        out = {}
        for body in bodies:
            j = np.array(body["joints19"], float).reshape(19, 4)
            xyz = j[:, :3] / CM_PER_M
            xyz[j[:, 3] < min_confidence] = np.nan
            out[int(body["id"])] = xyz
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{path}: expected bodies[] with id and joints19 (19 x 4 numbers) ({e})") from None
    return out


def spread_cameras(centres: dict[str, np.ndarray], n: int, up=(0.0, -1.0, 0.0)) -> list[str]:
    """``n`` camera names spread evenly in azimuth around the rig's vertical axis.

    centres: {name: camera centre [3]}; Panoptic's world has y pointing down, hence ``up``.
    Targets are the first camera's azimuth + k 360/n; each takes the nearest unused camera.
    """
    names = list(centres)
    if n > len(names):
        raise InputError(f"asked for {n} cameras but the calibration has {len(names)}")
    C = np.array([centres[k] for k in names])
    C = C - C.mean(axis=0)
    up = np.asarray(up, float) / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    azimuth = np.arctan2(C @ b, C @ a)
    chosen: list[str] = []
    for k in range(n):
        target = azimuth[0] + 2 * np.pi * k / n
        gap = np.abs(np.angle(np.exp(1j * (azimuth - target))))
        gap[[names.index(c) for c in chosen]] = np.inf
        chosen.append(names[int(np.argmin(gap))])
    return chosen


def observe(camera: Camera, R: np.ndarray, t: np.ndarray, joints_world: np.ndarray,
            noise_px: float, rng: np.random.Generator) -> np.ndarray:
    """COCO-17 world joints [17 x 3] -> OpenPose-style [17 x 3] (x, y, score 1 | 0 = not seen)."""
    px, _ = project_world(camera, R, t, joints_world)
    if noise_px > 0:
        px = px + rng.normal(0.0, noise_px, px.shape)
    seen = (np.isfinite(px).all(axis=1) & (px[:, 0] >= 0) & (px[:, 0] <= camera.width - 1)
            & (px[:, 1] >= 0) & (px[:, 1] <= camera.height - 1))
    out = np.zeros((len(px), 3))
    out[seen, :2] = px[seen]
    out[seen, 2] = 1.0
    return out


def convert(src: str | Path, out_dir: str | Path, conf: dict | None = None,
            overwrite: bool = False) -> Path:
    """Panoptic sequence folder -> scene folder of projected GT people (module docstring)."""
    conf = merge_options(conf, default_conf, "convert panoptic", option_constraints)
    src = Path(src)
    if not src.is_dir():
        raise InputError(f"{src}: Panoptic sequence folder not found")
    calib_paths = sorted(src.glob("calibration_*.json"))
    if not calib_paths:
        raise InputError(f"{src / 'calibration_<sequence>.json'}: file not found")
    if conf["camera_model"] not in ("OPENCV", "FULL_OPENCV"):
        raise InputError(f"convert panoptic: camera_model must be OPENCV or FULL_OPENCV, "
                         f"got {conf['camera_model']!r}")
    rig = read_calibration(calib_paths[0], conf["camera_model"])
    if conf["cameras"]:
        names = [str(c) for c in conf["cameras"]]
        unknown = [c for c in names if c not in rig]
        if unknown:
            raise InputError(f"{calib_paths[0]}: no HD camera(s) {unknown}; HD cameras: {sorted(rig)}")
    else:
        names = spread_cameras({k: camera_center(c.R, c.t_m) for k, c in rig.items()},
                               int(conf["num_cameras"]))
    pose_paths = sorted((src / "hdPose3d_stage1_coco19").glob("body3DScene_*.json"))
    if not pose_paths:
        raise InputError(f"{src / 'hdPose3d_stage1_coco19'}: no body3DScene_*.json files")

    rng = np.random.default_rng(conf["seed"])
    joints3d: dict[int, dict[int, np.ndarray]] = {}
    poses: dict[str, dict[int, PoseFrame]] = {n: {} for n in names}
    identities: dict[tuple[str, int], np.ndarray] = {}
    for path in pose_paths:
        frame = frame_index_from_name(path)
        people = {pid: skeleton.to_coco17(j, "PANOPTIC19", missing=np.nan)
                  for pid, j in read_bodies(path, conf["min_confidence"]).items()}
        joints3d[frame] = people
        for name in names:
            c = rig[name]
            entries, ids = [], []
            for pid, joints in people.items():
                kp = observe(c.camera, c.R, c.t_m, joints, conf["noise_px"], rng)
                if (kp[:, 2] > 0).sum() >= conf["min_visible_joints"]:
                    entries.append(kp)
                    ids.append(pid)
            order = rng.permutation(len(entries))
            kps = np.stack([entries[i] for i in order]) if entries else np.zeros((0, 17, 3))
            poses[name][frame] = PoseFrame(kps)
            identities[(name, frame)] = np.array([ids[i] for i in order], dtype=int)
    logger.info("panoptic: cameras %s, frames %s, %d person-views", names, sorted(joints3d),
                sum(len(v) for v in identities.values()))
    gt = GroundTruth(cam_from_world={n: (rig[n].R, rig[n].t_m) for n in names}, joints3d=joints3d,
                     identities=identities, joint_layout="COCO17",
                     info={"dataset": "panoptic", "sequence": src.name,
                           "observations": "GT projected with the cameras", **conf})
    return write_scene_folder(out_dir, {n: rig[n].camera for n in names}, poses=poses, gt=gt,
                              overwrite=overwrite)
