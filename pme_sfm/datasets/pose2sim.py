"""Pose2Sim single-person demo: 4 synchronised real videos with a Qualisys calibration.

Source folder (``../shared/data/pose2sim_single``): ``videos/cam01.mp4`` .. ``cam04.mp4``
(1088x1920 portrait, 60 fps) and ``calibration/Calib.qca.txt`` (Qualisys XML).

The Qualisys file is read as Pose2Sim's ``read_qca`` / ``calib_qca_fun`` read it:
- intrinsics are in 1/64 sub-pixels: focal, centre and distortion terms are divided by 64
  (and by the binning factor); the centre is then shifted by the fov_video left/top corner;
- image size = fov_video (right - left + 1) x (bottom - top + 1), divided by the binning factor;
- ``transform`` holds M = [[r11 r12 r13], [r21 r22 r23], [r31 r32 r33]] and the camera position C
  (mm). Pose2Sim takes M^T as the camera-to-world rotation, i.e. x_q = M (X - C) in the Qualisys
  camera frame, whose z axis points backwards and y up; rotating that frame by pi about its x
  axis gives the OpenCV camera: R = Rx(pi) M, t = -R C (C in metres).
The check that settles the convention: every camera's optical axis then points at the person
(the centroid of the camera centres is in front of all four).

Scene: cameras named after the videos ("cam01".."cam04"; the ``serial`` of each camera),
OPENCV intrinsics, videos/<camera>.mp4 (copied, or symlinked with media="symlink"),
gt/cameras.json. No poses/: run the detection stage on the videos.
"""
from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from pme_sfm.datasets import check_file, write_scene_folder
from pme_sfm.errors import InputError
from pme_sfm.options import Number, OneOf, merge_options
from pme_sfm.scene import VIDEO_EXTENSIONS, Camera, GroundTruth

logger = logging.getLogger(__name__)

QUALISYS_SUBPIXELS = 64.0
MM_PER_M = 1000.0
# Qualisys camera frame -> OpenCV camera frame: rotation by pi about x.
ROT_X_PI = np.diag([1.0, -1.0, -1.0])

default_conf = {
    "binning_factor": 1,   # as Pose2Sim's: 2 when the videos were filmed binned (e.g. 540p)
    "media": "copy",       # "copy" the videos into the scene, or "symlink" to the source files
}
option_constraints = {"binning_factor": Number(1, 16, integer=True), "media": OneOf(("copy", "symlink"))}


def _attr(tag: ET.Element, key: str, path: Path, camera: str) -> float:
    try:
        return float(tag.attrib[key])
    except (KeyError, ValueError):
        raise InputError(f"{path}: camera {camera!r}: <{tag.tag}> lacks a numeric {key!r}") from None


def read_qca(path: str | Path, binning_factor: int = 1
             ) -> tuple[dict[str, Camera], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Qualisys ``.qca.txt`` -> ({serial: OPENCV Camera}, {serial: (R, t metres)}), x_cam = R X + t."""
    path = check_file(Path(path), "a Qualisys calibration .qca.txt")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise InputError(f"{path}: not valid XML ({e})") from None
    cameras, poses = {}, {}
    for cam in root.findall("cameras/camera"):
        name = cam.attrib.get("serial")
        fov, intr, tr = cam.find("fov_video"), cam.find("intrinsic"), cam.find("transform")
        if not name or fov is None or intr is None or tr is None:
            raise InputError(f"{path}: each <camera> needs a serial, <fov_video>, <intrinsic> and "
                             "<transform>")

        def a(tag: ET.Element, key: str, name: str = name) -> float:
            return _attr(tag, key, path, name)

        left, top = a(fov, "left"), a(fov, "top")
        width = (a(fov, "right") - left + 1) / binning_factor
        height = (a(fov, "bottom") - top + 1) / binning_factor
        scale = QUALISYS_SUBPIXELS * binning_factor
        fx, fy = a(intr, "focalLengthU") / scale, a(intr, "focalLengthV") / scale
        cx, cy = a(intr, "centerPointU") / scale - left, a(intr, "centerPointV") / scale - top
        # Pose2Sim scales the distortion terms like the other intrinsics; we follow it.
        k1, k2 = a(intr, "radialDistortion1") / scale, a(intr, "radialDistortion2") / scale
        p1, p2 = a(intr, "tangentalDistortion1") / scale, a(intr, "tangentalDistortion2") / scale
        cameras[name] = Camera(name, "OPENCV", int(round(width)), int(round(height)),
                               [fx, fy, cx, cy, k1, k2, p1, p2])
        M = np.array([[a(tr, f"r{i}{j}") for j in (1, 2, 3)] for i in (1, 2, 3)])
        centre_m = np.array([a(tr, k) for k in ("x", "y", "z")]) / MM_PER_M
        R = ROT_X_PI @ M
        poses[name] = (R, -R @ centre_m)
    if not cameras:
        raise InputError(f"{path}: no <cameras>/<camera> entries")
    return cameras, poses


def video_size(path: Path) -> tuple[int, int]:
    """(width, height) of a video file, read with OpenCV."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise InputError(f"{path}: cannot open the video")
        return int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()


def convert(src: str | Path, out_dir: str | Path, conf: dict | None = None,
            overwrite: bool = False) -> Path:
    """Pose2Sim demo folder -> scene folder with videos and gt/cameras.json (module docstring)."""
    conf = merge_options(conf, default_conf, "convert pose2sim", option_constraints)
    if conf["media"] not in ("copy", "symlink"):
        raise InputError(f"convert pose2sim: media must be 'copy' or 'symlink', got {conf['media']!r}")
    src = Path(src)
    if not src.is_dir():
        raise InputError(f"{src}: Pose2Sim folder not found")
    qca = sorted((src / "calibration").glob("*.qca.txt"))
    if not qca:
        raise InputError(f"{src / 'calibration' / 'Calib.qca.txt'}: file not found (a Qualisys .qca.txt)")
    cameras, poses = read_qca(qca[0], int(conf["binning_factor"]))
    files, size_notes = {}, {}
    for name, cam in cameras.items():
        videos = [src / "videos" / f"{name}{ext}" for ext in VIDEO_EXTENSIONS]
        video = next((v for v in videos if v.is_file()), None)
        if video is None:
            raise InputError(f"{src / 'videos' / (name + '.mp4')}: file not found (the video of camera "
                             f"{name} in {qca[0]})")
        size = video_size(video)
        if size != (cam.width, cam.height):
            # The demo's cam01/cam02 videos are 1080 wide while the calibration says 1088 (an
            # encoder's 16-pixel padding). Like Pose2Sim, keep the intrinsics (pixel coordinates
            # of the decoded frame) and take the size from the video; refuse real mismatches.
            if max(abs(size[0] - cam.width) / cam.width, abs(size[1] - cam.height) / cam.height) > 0.01:
                raise InputError(f"{video}: video is {size[0]}x{size[1]} but {qca[0]} says camera "
                                 f"{name} is {cam.width}x{cam.height}")
            logger.warning("%s: video is %dx%d, calibration says %dx%d; using the video's size with "
                           "the calibrated intrinsics", video, *size, cam.width, cam.height)
            size_notes[name] = {"video": list(size), "calibration": [cam.width, cam.height]}
            cam.width, cam.height = size
        files[f"videos/{name}{video.suffix}"] = video
    gt = GroundTruth(cam_from_world=poses, info={"dataset": "pose2sim_single", **conf,
                                                 "size_mismatches": size_notes})
    return write_scene_folder(out_dir, cameras, gt=gt, files=files,
                              link_files=conf["media"] == "symlink", overwrite=overwrite)
