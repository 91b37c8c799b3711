"""The COLMAP database: one camera and one image per static camera, joints as keypoints.

Image ``i`` of the database is the scene camera ``cameras[i - 1]`` (image name = camera name,
camera id = image id = i). Keypoint row r of an image is row r of ``Observations`` for that camera,
so ``Observations.keys[camera][r]`` = (frame, person id, joint) of COLMAP's ``point2D_idx`` r.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm.reconstruction.correspondences import Observations
from pme_sfm.scene import Camera, opencv_to_colmap_px

logger = logging.getLogger(__name__)


@dataclass
class PairGeometry:
    """A calibrated two-view geometry estimated from joint matches (cam_b_from_cam_a)."""

    E: np.ndarray            # [3 x 3] essential matrix, x_b^T E x_a = 0 on normalised coordinates
    R: np.ndarray            # [3 x 3]
    t: np.ndarray            # [3], unit length
    inliers: np.ndarray      # [M] bool over the pair's matches


def estimate_pair_geometry(cam_a: Camera, cam_b: Camera, xy_a: np.ndarray, xy_b: np.ndarray,
                           max_error_px: float, confidence: float = 0.9999,
                           seed: int = 0) -> PairGeometry | None:
    """Essential matrix by RANSAC on undistorted normalised points (OpenCV, 4x faster than pycolmap's).

    xy_a, xy_b: [M x 2] matched OpenCV pixels. The pixel threshold is turned into a normalised one
    with the mean focal length of both cameras. Returns None when RANSAC finds no model.
    """
    import cv2

    if len(xy_a) < 5:
        return None
    na, nb = cam_a.undistort_to_normalized(xy_a), cam_b.undistort_to_normalized(xy_b)
    focal = np.mean([cam_a.K[0, 0], cam_a.K[1, 1], cam_b.K[0, 0], cam_b.K[1, 1]])
    cv2.setRNGSeed(int(seed))  # RANSAC sampling is the only randomness
    E, mask = cv2.findEssentialMat(na, nb, np.eye(3), method=cv2.RANSAC, prob=confidence,
                                   threshold=max_error_px / focal, maxIters=10000)
    if E is None or mask is None:
        return None
    E = E[:3]  # several solutions may be stacked; the first is the RANSAC winner
    inl = mask.ravel().astype(bool)
    _, R, t, pose_mask = cv2.recoverPose(E, na, nb, np.eye(3), mask=mask.copy())
    # recoverPose drops points behind either camera: keep only those as inliers
    inl &= pose_mask.ravel() > 0
    return PairGeometry(E=E, R=R, t=t.ravel() / max(np.linalg.norm(t), 1e-12), inliers=inl)


def write_database(path: str | Path, cameras: dict[str, Camera], obs: Observations,
                   matches: dict[tuple[str, str], np.ndarray],
                   geometries: dict[tuple[str, str], PairGeometry]) -> dict[str, int]:
    """Write cameras, images, keypoints, raw matches and verified two-view geometries.

    Returns {camera name: image id}. Keypoints are shifted to COLMAP's pixel convention.
    """
    import pycolmap

    image_ids = {name: i + 1 for i, name in enumerate(cameras)}
    with pycolmap.Database.open(str(path)) as db:
        for name, cam in cameras.items():
            db.write_camera(cam.to_pycolmap(camera_id=image_ids[name]), use_camera_id=True)
            db.write_image(pycolmap.Image(name=name, camera_id=image_ids[name],
                                          image_id=image_ids[name]), use_image_id=True)
            xy = obs.xy.get(name, np.zeros((0, 2)))
            db.write_keypoints(image_ids[name], opencv_to_colmap_px(xy).astype(np.float32).reshape(-1, 2))
        for (a, b), m in matches.items():
            db.write_matches(image_ids[a], image_ids[b], np.ascontiguousarray(m, dtype=np.uint32))
            geo = geometries.get((a, b))
            if geo is None:
                continue
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED)
            tvg.E = geo.E
            tvg.inlier_matches = np.ascontiguousarray(m[geo.inliers], dtype=np.uint32)
            tvg.cam2_from_cam1 = pycolmap.Rigid3d(pycolmap.Rotation3d(geo.R), geo.t)
            db.write_two_view_geometry(image_ids[a], image_ids[b], tvg)
    return image_ids
