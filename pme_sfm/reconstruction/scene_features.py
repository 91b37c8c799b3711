"""SIFT features of the static background, matched across cameras, and their COLMAP database rows.

People give correspondences across wide baselines; the static background gives dense, precise
structure where views overlap. This module

1. makes one background image per camera (``background_image``): the per-pixel median of
   ``num_frames`` evenly spaced frames (moving people vanish) or one chosen frame;
2. masks the people out (``people_mask``): boxes around each person's joints over the frames used,
   dilated; pixels covered by people in at least ``mask_min_coverage`` of them are excluded;
3. extracts SIFT with pycolmap (``extract_sift``) and matches every camera pair
   (``match_features``: nearest neighbours with Lowe's ratio test and a mutual check, then an
   essential-matrix RANSAC on the known intrinsics);
4. writes the rows into a COLMAP database (``write_scene_features``); the reconstruction's database step
   (``pme_sfm.reconstruction.database``) writes the joints' rows after them.

Data layout (the API of this module):

- ``SceneFeatures`` per camera: ``keypoints`` [N x 2] float OpenCV pixels (top-left pixel centre at
  (0, 0)) of the camera's full-resolution image, ``shapes`` [N x 4] the affine shape (a11, a12, a21,
  a22) in pixels (scale = sqrt(|det|), orientation = atan2(a21, a11)), ``descriptors`` [N x 128] uint8
  (COLMAP's SIFT, L1-root normalised, scaled to 0..255).
- matches: ``{(camera_a, camera_b): [M x 2] int}`` rows (index into features[camera_a], index into
  features[camera_b]), with camera_a before camera_b in the order of the cameras dict.

Database layout written by ``write_scene_features``: image ``image_ids[c]`` gets
``len(features[c].keypoints)`` keypoint rows (6 columns: x, y in COLMAP pixels + affine shape) and
as many descriptor rows of type SIFT (never UNDEFINED: those abort the process in COLMAP's matcher).
Joint keypoints of camera c appended afterwards start at row ``len(features[c].keypoints)``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.options import BOOL, FRACTION, POSITIVE, Number, OneOf, merge_options
from pme_sfm.scene import Camera, PoseFrame, find_media, opencv_to_colmap_px

logger = logging.getLogger(__name__)

default_conf = {
    "frames": "median",          # "median": per-pixel median of num_frames frames; or an int frame index
    "num_frames": 9,             # frames (evenly spaced over the media) for the median
    "max_image_size": 2000,      # SIFT on images downscaled so the long side is at most this (px)
    "max_num_features": 8192,    # per image (COLMAP's default)
    "peak_threshold": None,      # SIFT peak threshold; None = COLMAP's default
    "mask_people": True,         # drop features on people (needs poses/)
    "mask_margin_px": 20,        # dilation of each person box, pixels
    "mask_margin_rel": 0.15,     # ... plus this fraction of the box size
    "mask_min_coverage": 0.3,    # mask pixels covered by people in >= this fraction of the frames used
    "min_joint_score": 0.1,      # joints below this score do not span the person box
    "max_ratio": 0.8,            # Lowe's ratio test (COLMAP's default)
    "cross_check": True,         # keep mutual nearest neighbours only
    "verify": True,              # essential-matrix RANSAC on the known intrinsics per pair
    "max_error_px": 4.0,         # its inlier threshold (COLMAP's default for SIFT)
    "min_num_matches": 15,       # pairs with fewer (verified) matches are dropped
    "seed": 0,
}


@dataclass
class SceneFeatures:
    """SIFT features of one camera's background image (see the module docstring for conventions).

    keypoints: [N x 2] float64 OpenCV pixels; shapes: [N x 4] float64 affine (a11, a12, a21, a22);
    descriptors: [N x 128] uint8.
    """

    keypoints: np.ndarray
    shapes: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def scales(self) -> np.ndarray:
        """Feature scale [N] in pixels."""
        return np.sqrt(np.abs(self.shapes[:, 0] * self.shapes[:, 3] - self.shapes[:, 1] * self.shapes[:, 2]))

    @property
    def orientations(self) -> np.ndarray:
        """Feature orientation [N] in radians."""
        return np.arctan2(self.shapes[:, 2], self.shapes[:, 0])

    def subset(self, keep: np.ndarray) -> "SceneFeatures":
        return SceneFeatures(self.keypoints[keep], self.shapes[keep], self.descriptors[keep])

    def colmap_rows(self) -> np.ndarray:
        """Keypoint rows for the COLMAP database: [N x 6] float32 (x, y in COLMAP pixels, affine shape)."""
        return np.hstack([opencv_to_colmap_px(self.keypoints), self.shapes]).astype(np.float32)


option_constraints = {
    "frames": (OneOf(("median",)), Number(0, 10**9, integer=True)),
    "num_frames": Number(1, 1000, integer=True),
    "max_image_size": Number(64, 65536, integer=True),
    "max_num_features": Number(1, 10**6, integer=True),
    "peak_threshold": (POSITIVE, None),
    "mask_people": BOOL,
    "mask_margin_px": Number(0, 10**4),
    "mask_margin_rel": Number(0, 10),
    "mask_min_coverage": FRACTION,
    "min_joint_score": FRACTION,
    "max_ratio": Number(0, 1, low_open=True),
    "cross_check": BOOL,
    "verify": BOOL,
    "max_error_px": Number(0, 1000, low_open=True),
    "min_num_matches": Number(1, 10**6, integer=True),
    "seed": Number(0, 2**31 - 1, integer=True),
}


def merge_conf(config: dict | None) -> dict:
    return merge_options(config, default_conf, "scene features", option_constraints)


def select_frames(available: list[int], conf: dict) -> list[int]:
    """The frames a background image is made from (``frames`` / ``num_frames`` options)."""
    if not available:
        raise InputError("no frames in the media")
    choice = conf["frames"]
    if choice == "median":
        n = max(1, int(conf["num_frames"]))
        idx = np.unique(np.linspace(0, len(available) - 1, min(n, len(available))).round().astype(int))
        return [available[i] for i in idx]
    if isinstance(choice, (int, np.integer)) and not isinstance(choice, bool):
        if int(choice) not in available:
            raise InputError(f"frames={choice}: no such frame in the media (frames {available[0]}.."
                             f"{available[-1]})")
        return [int(choice)]
    raise InputError(f"frames={choice!r}: expected 'median' or a frame index")


def background_image(images: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median of same-size images [H x W x 3] (moving people vanish) -> uint8 image."""
    if not images:
        raise ValueError("no images")
    if len(images) == 1:
        return images[0]
    shapes = {im.shape for im in images}
    if len(shapes) != 1:
        raise InputError(f"frames of one camera differ in size: {sorted(shapes)}")
    return np.median(np.stack(images), axis=0).astype(np.uint8)


# ----------------------------------------------------------------------------- masks

def people_mask(image_size: tuple[int, int], pose_frames: list[PoseFrame], margin_px: float = 20.0,
                margin_rel: float = 0.15, min_coverage: float = 0.3,
                min_joint_score: float = 0.1) -> np.ndarray:
    """Boolean mask [H x W], True on people, from their joints over some frames.

    image_size: (width, height). Each person's box spans the joints scored >= min_joint_score,
    grown by ``margin_px + margin_rel * box size`` on each side. A pixel is masked when boxes cover
    it in at least ``min_coverage`` of the frames (a single frame: any box).
    """
    w, h = int(image_size[0]), int(image_size[1])
    if not pose_frames:
        return np.zeros((h, w), bool)
    cover = np.zeros((h, w), np.int32)
    for pf in pose_frames:
        frame_mask = np.zeros((h, w), bool)
        for kp in np.asarray(pf.keypoints).reshape(-1, *np.asarray(pf.keypoints).shape[1:]):
            ok = kp[:, 2] >= min_joint_score
            if ok.sum() < 2:
                continue
            lo, hi = kp[ok, :2].min(axis=0), kp[ok, :2].max(axis=0)
            grow = margin_px + margin_rel * (hi - lo)
            x0, y0 = np.floor(lo - grow).astype(int)
            x1, y1 = np.ceil(hi + grow).astype(int)
            frame_mask[max(y0, 0):max(min(y1 + 1, h), 0), max(x0, 0):max(min(x1 + 1, w), 0)] = True
        cover += frame_mask
    return cover >= max(1.0, min_coverage * len(pose_frames))


# ----------------------------------------------------------------------------- SIFT

def _extraction_options(conf: dict):
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = int(conf["max_num_features"])
    if conf["peak_threshold"] is not None:
        opts.sift.peak_threshold = float(conf["peak_threshold"])
    opts.num_threads = -1
    return opts


def extract_sift(image: np.ndarray, mask: np.ndarray | None = None, config: dict | None = None,
                 _extractor=None) -> SceneFeatures:
    """SIFT (pycolmap, CPU) of a BGR or grey uint8 image; features on ``mask`` (True) are dropped.

    The image is downscaled to ``max_image_size`` for extraction; keypoints and shapes are returned
    in the original image's OpenCV pixels.
    """
    import cv2
    import pycolmap

    conf = merge_conf(config)
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"{image.shape=}, {image.dtype=} but expected a uint8 [H x W (x 3)] image.")
    grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
    h, w = grey.shape
    factor = 1.0
    if conf["max_image_size"] and max(h, w) > conf["max_image_size"]:
        factor = max(h, w) / float(conf["max_image_size"])
        grey = cv2.resize(grey, (int(round(w / factor)), int(round(h / factor))), interpolation=cv2.INTER_AREA)
    extractor = _extractor or pycolmap.FeatureExtractor.create(_extraction_options(conf),
                                                               device=pycolmap.Device.cpu)
    kps, desc = extractor.extract_from_uint8_array(np.ascontiguousarray(grey))
    rows = np.array([(k.x, k.y, k.a11, k.a12, k.a21, k.a22) for k in kps], dtype=np.float64).reshape(-1, 6)
    descriptors = np.ascontiguousarray(desc.data, dtype=np.uint8).reshape(-1, 128)
    # COLMAP pixels of the downscaled image -> OpenCV pixels of the original
    sx, sy = w / grey.shape[1], h / grey.shape[0]
    xy = rows[:, :2] * [sx, sy] - 0.5
    shapes = rows[:, 2:] * [sx, sx, sy, sy]
    feats = SceneFeatures(xy, shapes, descriptors)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != (h, w):
            raise ValueError(f"{mask.shape=} but expected the image's {(h, w)}.")
        ix = np.clip(np.round(xy[:, 0]).astype(int), 0, w - 1)
        iy = np.clip(np.round(xy[:, 1]).astype(int), 0, h - 1)
        feats = feats.subset(~mask[iy, ix])
    return feats


# ----------------------------------------------------------------------------- matching

def _mutual_ratio_matches(desc_a: np.ndarray, desc_b: np.ndarray, max_ratio: float,
                          cross_check: bool) -> np.ndarray:
    """[M x 2] index pairs: nearest neighbours passing the ratio test (and mutual when cross_check)."""
    import cv2

    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), np.int64)
    da, db = desc_a.astype(np.float32), desc_b.astype(np.float32)
    bf = cv2.BFMatcher(cv2.NORM_L2)

    def ratio(knn):
        out = np.full(len(knn), -1, np.int64)
        for i, pair in enumerate(knn):
            if len(pair) == 2 and pair[0].distance < max_ratio * pair[1].distance:
                out[i] = pair[0].trainIdx
        return out

    ab = ratio(bf.knnMatch(da, db, k=2))
    idx_a = np.flatnonzero(ab >= 0)
    if cross_check and len(idx_a):
        ba = ratio(bf.knnMatch(db, da, k=2))
        idx_a = idx_a[ba[ab[idx_a]] == idx_a]
    return np.stack([idx_a, ab[idx_a]], axis=1).astype(np.int64)


def verify_matches(cam_a: Camera, cam_b: Camera, xy_a: np.ndarray, xy_b: np.ndarray,
                   max_error_px: float, seed: int = 0) -> np.ndarray:
    """Inlier mask [M] of an essential-matrix RANSAC on undistorted normalised points."""
    import cv2

    if len(xy_a) < 5:
        return np.zeros(len(xy_a), bool)
    na, nb = cam_a.undistort_to_normalized(xy_a), cam_b.undistort_to_normalized(xy_b)
    focal = np.mean([cam_a.K[0, 0], cam_a.K[1, 1], cam_b.K[0, 0], cam_b.K[1, 1]])
    cv2.setRNGSeed(int(seed))
    E, mask = cv2.findEssentialMat(na, nb, np.eye(3), method=cv2.RANSAC, prob=0.9999,
                                   threshold=max_error_px / focal, maxIters=10000)
    if E is None or mask is None:
        return np.zeros(len(xy_a), bool)
    return mask.ravel().astype(bool)


def match_features(features: dict[str, SceneFeatures], cameras: dict[str, Camera] | None = None,
                   config: dict | None = None) -> dict[tuple[str, str], np.ndarray]:
    """Match every camera pair -> {(a, b): [M x 2] int64 (row in features[a], row in features[b])}.

    Pairs are ordered as ``features`` lists the cameras. With ``cameras`` and ``verify`` the
    matches are the inliers of an essential-matrix RANSAC; pairs below ``min_num_matches`` are dropped.
    """
    conf = merge_conf(config)
    names = list(features)
    out: dict[tuple[str, str], np.ndarray] = {}
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            m = _mutual_ratio_matches(features[a].descriptors, features[b].descriptors,
                                      float(conf["max_ratio"]), bool(conf["cross_check"]))
            raw = len(m)
            if conf["verify"] and cameras is not None and len(m):
                inl = verify_matches(cameras[a], cameras[b], features[a].keypoints[m[:, 0]],
                                     features[b].keypoints[m[:, 1]], float(conf["max_error_px"]),
                                     int(conf["seed"]))
                m = m[inl]
            logger.debug("scene features %s-%s: %d matches, %d kept", a, b, raw, len(m))
            if len(m) >= int(conf["min_num_matches"]):
                out[(a, b)] = m
    return out


# ----------------------------------------------------------------------------- the scene

def scene_background_images(scene_dir: str | Path, cameras: dict[str, Camera],
                            config: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, list[int]]]:
    """One background image per camera that has media -> ({camera: BGR image}, {camera: frames used})."""
    from pme_sfm.detect.media import frame_indices, open_media, read_frames

    conf = merge_conf(config)
    scene_dir = Path(scene_dir)
    images, used = {}, {}
    for name, cam in cameras.items():
        path = find_media(scene_dir, name)
        if path is None:
            logger.info("scene features: camera %s has no media, skipped", name)
            continue
        media = open_media(path)
        frames = select_frames(frame_indices(media), conf)
        imgs = read_frames(media, frames)
        img = background_image([imgs[f] for f in frames])
        if img.shape[:2] != (cam.height, cam.width):
            raise InputError(f"{path}: images are {img.shape[1]}x{img.shape[0]} but cameras.json says "
                             f"{cam.width}x{cam.height} for camera {name!r}")
        images[name], used[name] = img, frames
    return images, used


def extract_scene_features(scene_dir: str | Path, config: dict | None = None
                           ) -> tuple[dict[str, SceneFeatures], dict[tuple[str, str], np.ndarray],
                                      dict[str, np.ndarray]]:
    """Background SIFT of every camera with media in a scene folder, people masked, matched.

    Returns (features {camera: SceneFeatures}, matches {(a, b): [M x 2]}, images {camera: BGR
    background image}). Cameras without media are absent. People are masked from ``poses/``
    when the scene has them.
    """
    from tqdm import tqdm

    from pme_sfm.scene import load_scene

    import pycolmap

    conf = merge_conf(config)
    scene = load_scene(scene_dir, require_poses=False)
    images, used = scene_background_images(scene.root, scene.cameras, conf)
    if not images:
        raise InputError(f"{scene.root}: no videos/ or images/ for any camera; background features need media")
    extractor = pycolmap.FeatureExtractor.create(_extraction_options(conf), device=pycolmap.Device.cpu)
    features = {}
    for name in tqdm(list(images), desc="background SIFT", unit="camera", leave=False):
        cam = scene.cameras[name]
        mask = None
        if conf["mask_people"] and scene.poses.get(name):
            per_cam = scene.poses[name]
            frames = [per_cam[f] for f in used[name] if f in per_cam]
            mask = people_mask((cam.width, cam.height), frames, conf["mask_margin_px"],
                               conf["mask_margin_rel"], conf["mask_min_coverage"], conf["min_joint_score"])
        features[name] = extract_sift(images[name], mask, conf, _extractor=extractor)
        logger.info("scene features: %s: %d SIFT features%s", name, len(features[name]),
                    "" if mask is None else f" ({mask.mean():.0%} of the image masked)")
    matches = match_features(features, {n: scene.cameras[n] for n in features}, conf)
    return features, matches, images


# ----------------------------------------------------------------------------- database

def write_scene_features(database_path: str | Path, image_ids: dict[str, int],
                         features: dict[str, SceneFeatures],
                         matches: dict[tuple[str, str], np.ndarray]) -> None:
    """Write SIFT keypoints, descriptors and raw matches into an existing COLMAP database.

    The cameras and images (``image_ids`` {camera: image id}) must already be in the database and
    must have no keypoints yet. Keypoints go in as 6-column rows (COLMAP pixels, affine shape),
    descriptors as type SIFT. No two-view geometry is written: estimate it after the joints are
    written, on all matches of a pair (``pme_sfm.reconstruction.database``). Joint rows of camera c then start at row
    ``len(features[c])``.
    """
    import pycolmap

    with pycolmap.Database.open(str(database_path)) as db:
        for name, feats in features.items():
            if name not in image_ids:
                continue
            image_id = int(image_ids[name])
            if not db.exists_image(image_id):
                raise ValueError(f"{database_path}: image id {image_id} ({name}) is not in the database.")
            if db.exists_keypoints(image_id):
                raise ValueError(f"{database_path}: image {name} already has keypoints; write the SIFT rows "
                                 "first, then append the joints.")
            desc = np.ascontiguousarray(feats.descriptors, dtype=np.uint8).reshape(-1, 128)
            db.write_keypoints(image_id, np.ascontiguousarray(feats.colmap_rows()))
            # type SIFT explicitly: UNDEFINED descriptors abort the process in the matcher
            db.write_descriptors(image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, desc))
        for (a, b), m in matches.items():
            if a in image_ids and b in image_ids and len(m):
                db.write_matches(int(image_ids[a]), int(image_ids[b]), np.ascontiguousarray(m, dtype=np.uint32))
