"""CMU Panoptic "pizza" (Faster-VoxelPose demo): 5 real 960x512 views of 4 people, one instant.

Source folder (``../shared/data/panoptic_pizza``): ``view_0.jpg`` .. ``view_4.jpg`` and
``calibration.json`` = ``{"customized_sequence": [5 x {R, T, fx, fy, cx, cy, k, p}]}`` in
VoxelPose's convention (x_cam = R (X_mm - T), T = camera centre in mm) and in the ORIGINAL
1920x1080 pixels. The images were made by x_img = (x - 960) / s + 480, y_img = (y - 540) / s + 256
with s = 1080 / 512 (height fitted, sides padded).

So in the images fx' = fx / s, cx' = (cx - 960) / s + 480 (same for y). Distortion acts on
normalised coordinates, before the intrinsics, so k and p are unchanged by the rescale.
VoxelPose's k = (k1, k2, k3) and p = (p1, p2) are OpenCV's (from Panoptic's distCoef).

Scene: cameras "view_0".."view_4", images/<camera>/000000.jpg (copied), gt/cameras.json
(R, t = -R C in metres). No poses/: run the detection stage on the images.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pme_sfm.datasets import check_file, write_scene_folder
from pme_sfm.errors import InputError
from pme_sfm.options import OneOf, merge_options
from pme_sfm.scene import Camera, GroundTruth, load_json

logger = logging.getLogger(__name__)

MM_PER_M = 1000.0
ORIGINAL_SIZE = (1920, 1080)
IMAGE_SIZE = (960, 512)
# Hand-labelled person boxes (x1, y1, x2, y2) of the 4 people in the 5 views (960x512 pixels), by view
# index: A = maroon shirt, B = blue plaid shirt, C = pink checked shirt, D = grey T-shirt. They name
# the same person in every view, so the 2D backends can be checked against the calibration without
# the detector or the matching (tests/test_plugins.py, tools/eval_pose_crops.py).
PERSON_BOXES = {
    0: {"D": (520, 170, 640, 511), "A": (345, 150, 445, 385), "B": (110, 115, 300, 511), "C": (85, 115, 215, 410)},
    1: {"D": (240, 185, 375, 410), "A": (305, 435, 430, 511), "C": (590, 255, 810, 511), "B": (620, 200, 750, 430)},
    2: {"D": (630, 155, 770, 511), "A": (605, 75, 705, 360), "B": (290, 100, 420, 460), "C": (340, 80, 440, 370)},
    3: {"A": (635, 180, 785, 490), "B": (360, 0, 470, 227), "C": (475, 0, 595, 278), "D": (275, 255, 465, 511)},
    4: {"A": (112, 82, 247, 511), "C": (232, 10, 440, 511), "B": (432, 56, 682, 511), "D": (395, 116, 456, 343)},
}

default_conf = {
    # FULL_OPENCV keeps VoxelPose's k3; OPENCV drops it, which moves the image corners by
    # 13-25 px in views 0-2 (0.1 px halfway out), so the default keeps it.
    "camera_model": "FULL_OPENCV",
}
option_constraints = {"camera_model": OneOf(("OPENCV", "FULL_OPENCV"))}


def image_from_original_px(xy: np.ndarray) -> np.ndarray:
    """Original 1920x1080 pixels [N x 2] -> demo image pixels (the README's mapping)."""
    s = ORIGINAL_SIZE[1] / IMAGE_SIZE[1]
    xy = np.asarray(xy, float)
    return np.stack([(xy[..., 0] - ORIGINAL_SIZE[0] / 2) / s + IMAGE_SIZE[0] / 2,
                     (xy[..., 1] - ORIGINAL_SIZE[1] / 2) / s + IMAGE_SIZE[1] / 2], axis=-1)


def camera_from_voxelpose(name: str, entry: dict, model: str = "FULL_OPENCV") -> Camera:
    """One VoxelPose camera (original pixels) -> Camera in the 960x512 demo image."""
    s = ORIGINAL_SIZE[1] / IMAGE_SIZE[1]
    fx, fy = float(entry["fx"]) / s, float(entry["fy"]) / s
    cx, cy = image_from_original_px(np.array([float(entry["cx"]), float(entry["cy"])]))
    k = np.array(entry["k"], float).reshape(-1)
    p = np.array(entry["p"], float).reshape(-1)
    if len(k) != 3 or len(p) != 2:
        raise ValueError(f"k must have 3 values and p 2, got {len(k)} and {len(p)}")
    params = [fx, fy, cx, cy, k[0], k[1], p[0], p[1]]
    if model == "FULL_OPENCV":
        params += [k[2], 0.0, 0.0, 0.0]
    elif model != "OPENCV":
        raise ValueError(f"camera_model must be OPENCV or FULL_OPENCV, got {model!r}")
    return Camera(name, model, IMAGE_SIZE[0], IMAGE_SIZE[1], params)


def read_calibration(path: str | Path, camera_model: str = "FULL_OPENCV"
                     ) -> tuple[dict[str, Camera], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """``calibration.json`` -> ({"view_i": Camera}, {"view_i": (R, t metres)}), x_cam = R X + t."""
    path = Path(path)
    data = load_json(path, "the VoxelPose calibration.json")
    try:
        entries = data["customized_sequence"]
    except (KeyError, TypeError) as e:
        raise InputError(f"{path}: expected {{\"customized_sequence\": [...]}} ({e})") from None
    cameras, poses = {}, {}
    for i, entry in enumerate(entries):
        name = f"view_{i}"
        try:
            cameras[name] = camera_from_voxelpose(name, entry, camera_model)
            R = np.array(entry["R"], float).reshape(3, 3)
            centre_m = np.array(entry["T"], float).reshape(3) / MM_PER_M
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{path}: camera {i}: expected R, T, fx, fy, cx, cy, k (3), p (2) "
                             f"({e})") from None
        poses[name] = (R, -R @ centre_m)
    if not cameras:
        raise InputError(f"{path}: no cameras in customized_sequence")
    return cameras, poses


def convert(src: str | Path, out_dir: str | Path, conf: dict | None = None,
            overwrite: bool = False) -> Path:
    """Pizza folder -> scene folder with images and gt/cameras.json (module docstring)."""
    conf = merge_options(conf, default_conf, "convert pizza", option_constraints)
    if conf["camera_model"] not in ("OPENCV", "FULL_OPENCV"):
        raise InputError(f"convert pizza: camera_model must be OPENCV or FULL_OPENCV, "
                         f"got {conf['camera_model']!r}")
    src = Path(src)
    if not src.is_dir():
        raise InputError(f"{src}: pizza folder not found")
    cameras, poses = read_calibration(src / "calibration.json", conf["camera_model"])
    files = {f"images/{name}/000000.jpg": check_file(src / f"{name}.jpg", f"the image of {name}")
             for name in cameras}
    gt = GroundTruth(cam_from_world=poses, info={"dataset": "panoptic_pizza",
                                                 "camera_model": conf["camera_model"]})
    return write_scene_folder(out_dir, cameras, gt=gt, files=files, overwrite=overwrite)
