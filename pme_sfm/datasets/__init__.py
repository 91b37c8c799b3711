"""Readers for real multi-camera datasets and their conversion into scene folders.

One module per dataset (``shelf``, ``panoptic``, ``pizza``, ``pose2sim``): readers that
parse the dataset's own files into numpy arrays / dataclasses, pure functions that
derive what the scene needs (intrinsics in the scene's pixel convention, world->camera
poses in metres, identities), and a ``convert(src, out_dir, conf, overwrite)`` that
writes the scene folder. The stage ``pme_sfm.datasets.convert`` picks one by name.

This module holds the few helpers they share: geometry in the scene's conventions
(x_cam = R X + t, metres) and an atomic scene writer that can also place media and
verbatim pose files next to what ``pme_sfm.scene.write_scene`` writes.
"""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np

from pme_sfm.atomic import atomic_dir
from pme_sfm.errors import InputError
from pme_sfm.scene import Camera, GroundTruth, PoseFrame, write_cameras, write_gt, write_pose_frames

logger = logging.getLogger(__name__)

def project_world(camera: Camera, R: np.ndarray, t: np.ndarray, points_world: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """World points [N x 3] -> (OpenCV pixels [N x 2], depth [N]); NaN points stay NaN.

    Points behind the camera get NaN pixels: ``cv2.projectPoints`` would mirror them
    into the image.
    """
    pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
    cam = pts @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    depth = cam[:, 2]
    px = np.full((len(pts), 2), np.nan)
    ok = np.isfinite(cam).all(axis=1) & (depth > 1e-6)
    if ok.any():
        px[ok] = camera.project(cam[ok])
    return px, depth


def check_file(path: Path, what: str) -> Path:
    """``path`` if it is a file, else InputError naming it and what it should be."""
    if not path.is_file():
        raise InputError(f"{path}: file not found (expected {what})")
    return path


def write_scene_folder(out_dir: str | Path, cameras: dict[str, Camera],
                       poses: dict[str, dict[int, PoseFrame]] | None = None,
                       gt: GroundTruth | None = None,
                       files: dict[str, Path] | None = None,
                       link_files: bool = False, overwrite: bool = False) -> Path:
    """Write a scene folder atomically, as ``pme_sfm.scene.write_scene`` does, plus ``files``.

    files: {path relative to the scene: source file}, copied (or symlinked to the
    absolute source path when ``link_files``): media, or pose files kept verbatim
    (e.g. BODY_25 OpenPose JSON, which ``load_scene`` converts on reading).
    """
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        write_cameras(tmp / "cameras.json", cameras)
        for cam, frames in (poses or {}).items():
            write_pose_frames(tmp / "poses" / cam, frames)
        for rel, src in (files or {}).items():
            dst = tmp / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            if link_files:
                os.symlink(Path(src).resolve(), dst)
            else:
                shutil.copyfile(src, dst)
        if gt is not None:
            write_gt(tmp / "gt", gt)
    logger.info("wrote scene %s (%d cameras)", out_dir, len(cameras))
    return out_dir
