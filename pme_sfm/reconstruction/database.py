"""The COLMAP database: one camera and one image per static camera, joints (and background SIFT) as keypoints.

Image ``i`` of the database is the scene camera ``cameras[i - 1]`` (image name = camera name,
camera id = image id = i). Keypoint rows of an image:

- joints only: row r is row r of ``Observations`` for that camera, so
  ``Observations.keys[camera][r]`` = (frame, person id, joint) of COLMAP's ``point2D_idx`` r;
- with background SIFT (``SceneRows``): the camera's ``n = offsets[camera]`` SIFT keypoints come
  first (rows 0..n-1, with SIFT descriptors), the joints after them: ``point2D_idx = n + r`` is
  joint row r (``joint_row_offsets``). Joint matches are offset accordingly and every pair's
  two-view geometry is estimated on all its matches (``combined_geometries``).
  ``index_keys`` pads the per-row keys with (-1, -1, -1) for the SIFT rows, so in
  keypoints_index.npz row i is still ``point2D_idx`` i.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.geometry import PairGeometry, estimate_essential, sampson_error_px
from pme_sfm.reconstruction.correspondences import Observations
from pme_sfm.scene import Camera, Scene, find_media, opencv_to_colmap_px

if TYPE_CHECKING:
    from pme_sfm.reconstruction.pairs import Correspondences, VerifiedPairs

logger = logging.getLogger(__name__)


@dataclass
class SceneRows:
    """Background SIFT of the scene for the database (see ``pme_sfm.reconstruction.scene_features``).

    features: {camera: SceneFeatures}; matches: {(a, b): [M x 2] rows of features[a], features[b]};
    images: {camera: BGR background image} (point colours).
    """

    features: dict
    matches: dict[tuple[str, str], np.ndarray]
    images: dict[str, np.ndarray]

    def offsets(self, cameras) -> dict[str, int]:
        return joint_row_offsets(cameras, self)


def joint_row_offsets(cameras, rows: SceneRows | None) -> dict[str, int]:
    """{camera: database row of its first joint} (0 for every camera without SIFT)."""
    feats = rows.features if rows is not None else {}
    return {c: int(len(feats[c])) if c in feats else 0 for c in cameras}


def check_scene_feature_media(scene: Scene, mode) -> None:
    """``scene_features`` true needs media: say so before any pair geometry is estimated."""
    if mode is True and not any(find_media(scene.root, c) for c in scene.camera_names):
        raise InputError(f"{scene.root}: scene_features is on but no camera has videos/ or images/")


def scene_feature_rows(scene: Scene, mode, options: dict | None = None) -> SceneRows | None:
    """Background SIFT of the scene, or None when ``mode`` is False, or "auto" and no camera has media.

    mode: True, False or "auto". True without media is an InputError.
    """
    if mode is False or mode is None:
        return None
    if mode not in (True, "auto"):
        raise InputError(f"reconstruct: scene_features must be true, false or 'auto', got {mode!r}")
    if not any(find_media(scene.root, c) for c in scene.camera_names):
        if mode is True:
            raise InputError(f"{scene.root}: scene_features is on but no camera has videos/ or images/")
        return None
    from pme_sfm.reconstruction.scene_features import extract_scene_features

    features, matches, images = extract_scene_features(scene.root, options)
    logger.info("scene features: %s SIFT keypoints, %s matches",
                {c: len(f) for c, f in features.items()}, {f"{a}-{b}": len(m) for (a, b), m in matches.items()})
    return SceneRows(features=features, matches=matches, images=images)


def combined_geometries(cameras: dict[str, Camera], obs: Observations,
                        joint_matches: dict[tuple[str, str], np.ndarray], rows: SceneRows,
                        joint_max_error_px: float, sift_max_error_px: float, min_num_inliers: int,
                        confidence: float = 0.9999, seed: int = 0
                        ) -> tuple[dict[tuple[str, str], np.ndarray], dict[tuple[str, str], PairGeometry]]:
    """Matches in database rows (SIFT first, joints offset) and one two-view geometry per pair on all of them.

    The essential matrix is fitted by RANSAC on all matches of the pair with the joint threshold;
    SIFT matches then count as inliers only within ``sift_max_error_px`` (Sampson), joints within
    ``joint_max_error_px``. Pairs with fewer than ``min_num_inliers`` inliers get no geometry.
    Returns ({(a, b): [M x 2] uint32 rows}, {(a, b): PairGeometry}).
    """
    offsets = joint_row_offsets(cameras, rows)
    order = {c: i for i, c in enumerate(cameras)}
    pairs: dict[tuple[str, str], list] = {}
    for (a, b), m in rows.matches.items():
        if a in cameras and b in cameras:
            key, m = ((a, b), m) if order[a] < order[b] else ((b, a), np.asarray(m)[:, ::-1])
            pairs.setdefault(key, [None, None])[0] = np.asarray(m, np.int64)
    for (a, b), m in joint_matches.items():
        key, m = ((a, b), m) if order[a] < order[b] else ((b, a), np.asarray(m)[:, ::-1])
        pairs.setdefault(key, [None, None])[1] = np.asarray(m, np.int64) + [offsets[key[0]], offsets[key[1]]]

    def xy(c):
        sift = rows.features[c].keypoints if c in rows.features else np.zeros((0, 2))
        return np.vstack([sift, obs.xy.get(c, np.zeros((0, 2)))])

    all_matches, geometries = {}, {}
    for (a, b), (ms, mj) in pairs.items():
        ms = np.zeros((0, 2), np.int64) if ms is None else ms
        mj = np.zeros((0, 2), np.int64) if mj is None else mj
        m = np.vstack([ms, mj]).astype(np.uint32)
        all_matches[(a, b)] = m
        xa, xb = xy(a)[m[:, 0]], xy(b)[m[:, 1]]
        geo = estimate_essential(cameras[a], cameras[b], xa, xb, joint_max_error_px, confidence, seed)
        if geo is None:
            continue
        is_sift = np.arange(len(m)) < len(ms)
        geo.inliers &= ~is_sift | (sampson_error_px(geo, cameras[a], cameras[b], xa, xb) <= sift_max_error_px)
        logger.debug("pair %s-%s: %d SIFT + %d joint matches, %d + %d inliers", a, b, len(ms), len(mj),
                     int(geo.inliers[is_sift].sum()), int(geo.inliers[~is_sift].sum()))
        if geo.inliers.sum() >= min_num_inliers:
            geometries[(a, b)] = geo
    return all_matches, geometries


def image_row_keys(image_ids: dict[str, int], obs: Observations, rows: SceneRows | None = None
                   ) -> dict[int, np.ndarray]:
    """{image id: [num rows] int64} key of every database row: packed (frame, person, joint) for joints,
    a negative number unique over the database for SIFT rows (so no two SIFT points share a key)."""
    offsets = joint_row_offsets(image_ids, rows)
    out = {}
    for c, iid in image_ids.items():
        joints = obs.packed(c) if c in obs.keys else np.zeros(0, np.int64)
        sift = -(1 + (np.int64(iid) << 32) + np.arange(offsets[c], dtype=np.int64))
        out[iid] = np.concatenate([sift, joints])
    return out


def index_keys(keys: dict[str, np.ndarray], rows: SceneRows | None = None) -> dict[str, np.ndarray]:
    """Per-camera (frame, person id, joint) of every database row: (-1, -1, -1) for the SIFT rows first."""
    offsets = joint_row_offsets(keys, rows)
    return {c: np.vstack([np.full((offsets[c], 3), -1, np.int64), np.asarray(k, np.int64).reshape(-1, 3)])
            for c, k in keys.items()}


@dataclass
class ColmapDatabase:
    """Step 3 of ``reconstruct``: the database written, and what its rows are."""

    path: Path
    image_ids: dict[str, int]                          # {camera: image id = camera id}
    image_keys: dict[int, np.ndarray]                  # ``image_row_keys``: the key of every row
    scene_rows: SceneRows | None                       # background SIFT first in each image, or None
    matches: dict[tuple[str, str], np.ndarray]         # in database rows (SIFT and joints)
    geometries: dict[tuple[str, str], PairGeometry]    # ... verified two-view geometries


def build_database(scene: Scene, corr: Correspondences, pairs: VerifiedPairs, path: Path,
                   conf: dict) -> ColmapDatabase:
    """The COLMAP database of the correspondences (and the scene's background SIFT, unless poses
    are fixed or ``scene_features`` is off)."""
    obs, noise = corr.observations, float(conf["joint_noise_px"])
    # background SIFT first in each image, joints after (this module's docstring: the row offsets)
    sift = scene_feature_rows(scene, False if conf["fixed_cam_from_world"] else conf["scene_features"],
                              conf["scene_feature_options"])  # fixed poses: joints only
    matches, geometries = corr.matches, pairs.geometries
    if sift is not None:
        matches, geometries = combined_geometries(
            scene.cameras, obs, corr.matches, sift, conf["two_view_max_error"] * noise,
            conf["scene_feature_options"].get("max_error_px", 4.0), conf["min_num_inliers"],
            conf["two_view_confidence"], conf["seed"])
    image_ids = write_database(path, scene.cameras, obs, matches, geometries, scene_rows=sift)
    return ColmapDatabase(path, image_ids, image_row_keys(image_ids, obs, sift), sift, matches, geometries)


def write_database(path: str | Path, cameras: dict[str, Camera], obs: Observations,
                   matches: dict[tuple[str, str], np.ndarray],
                   geometries: dict[tuple[str, str], PairGeometry],
                   scene_rows: SceneRows | None = None) -> dict[str, int]:
    """``_write_database``, with SQLite's failures (a full disk, no permission), which pycolmap
    raises as RuntimeError, as an OSError naming the database."""
    import errno

    try:
        return _write_database(path, cameras, obs, matches, geometries, scene_rows)
    except RuntimeError as e:
        raise OSError(errno.EIO, f"the COLMAP database could not be written ({e})", str(path)) from None


def _write_database(path: str | Path, cameras: dict[str, Camera], obs: Observations,
                    matches: dict[tuple[str, str], np.ndarray],
                    geometries: dict[tuple[str, str], PairGeometry],
                    scene_rows: SceneRows | None = None) -> dict[str, int]:
    """Write cameras, images, keypoints, raw matches and verified two-view geometries.

    Returns {camera name: image id}. Keypoints are shifted to COLMAP's pixel convention.
    With ``scene_rows`` each image's SIFT keypoints (6 columns, with SIFT-typed descriptors:
    UNDEFINED ones abort COLMAP's matcher) come first and the joints follow with an identity affine
    shape and no descriptors; ``matches`` / ``geometries`` must then be in database rows
    (``combined_geometries``).
    """
    import pycolmap

    image_ids = {name: i + 1 for i, name in enumerate(cameras)}
    feats = scene_rows.features if scene_rows is not None else {}
    with pycolmap.Database.open(str(path)) as db:
        for name, cam in cameras.items():
            db.write_camera(cam.to_pycolmap(camera_id=image_ids[name]), use_camera_id=True)
            db.write_image(pycolmap.Image(name=name, camera_id=image_ids[name],
                                          image_id=image_ids[name]), use_image_id=True)
            xy = opencv_to_colmap_px(obs.xy.get(name, np.zeros((0, 2)))).astype(np.float32).reshape(-1, 2)
            if scene_rows is None:
                db.write_keypoints(image_ids[name], xy)
                continue
            joints = np.zeros((len(xy), 6), np.float32)
            joints[:, :2], joints[:, 2], joints[:, 5] = xy, 1.0, 1.0
            if name in feats and len(feats[name]):
                sift = feats[name].colmap_rows()
                desc = np.ascontiguousarray(feats[name].descriptors, dtype=np.uint8).reshape(-1, 128)
                db.write_keypoints(image_ids[name], np.ascontiguousarray(np.vstack([sift, joints])))
                db.write_descriptors(image_ids[name],
                                     pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, desc))
            else:
                db.write_keypoints(image_ids[name], joints)
        for (a, b), m in matches.items():
            db.write_matches(image_ids[a], image_ids[b], np.ascontiguousarray(m, dtype=np.uint32))
            geo = geometries.get((a, b))
            if geo is None:
                continue
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED)
            tvg.E = geo.E
            tvg.inlier_matches = np.ascontiguousarray(np.asarray(m)[geo.inliers], dtype=np.uint32)
            tvg.cam2_from_cam1 = pycolmap.Rigid3d(pycolmap.Rotation3d(geo.R), geo.t)
            db.write_two_view_geometry(image_ids[a], image_ids[b], tvg)
    return image_ids


def scene_feature_report(model, image_ids: dict[str, int], rows: SceneRows | None,
                         matches: dict[tuple[str, str], np.ndarray],
                         geometries: dict[tuple[str, str], PairGeometry]) -> dict:
    """report.json's "scene_features": offsets, SIFT counts, inliers per pair, SIFT and joint points in the model."""
    if rows is None:
        return {"enabled": False}
    offsets = joint_row_offsets(image_ids, rows)
    pairs = {}
    for (a, b), m in matches.items():
        is_sift = np.asarray(m)[:, 0] < offsets[a]
        geo = geometries.get((a, b))
        inl = geo.inliers if geo is not None else np.zeros(len(m), bool)
        pairs[f"{a}-{b}"] = {"sift_matches": int(is_sift.sum()), "sift_inliers": int((inl & is_sift).sum()),
                             "joint_matches": int((~is_sift).sum()), "joint_inliers": int((inl & ~is_sift).sum())}
    n_sift = sum(1 for p in model.points3D.values()
                 if p.track.elements[0].point2D_idx < offsets[model.image(p.track.elements[0].image_id).name])
    return {"enabled": True, "joint_row_offset": offsets,
            "num_sift_keypoints": {c: int(len(f)) for c, f in rows.features.items()},
            "pairs": pairs, "num_scene_points3D": int(n_sift),
            "num_joint_points3D": int(model.num_points3D() - n_sift)}
