"""Shelf (Belagiannis et al. 2014), 4D-Association release: 5 cameras, frames 300-600.

Source folder (``../shared/data/shelf``):
- ``calibration_4da.json``: cameras "0".."4" with ``K`` (3x3 row-major), ``RT`` (3x4 world->camera,
  metres), ``imgSize`` [w, h]; no distortion.
- ``gt_4da.txt``: header ``15 301``; per frame ``n`` then per person its actor id and a 4 x 15 block
  (rows x, y, z, valid), SHELF15 joint order, metres.
- ``openpose/cam<k>/<frame:06d>_keypoints.json``: OpenPose BODY_25 detections (pixels).

Scene: cameras "cam0".."cam4" (camera "k" of the calibration = detection folder ``cam<k>``),
PINHOLE intrinsics, the OpenPose files copied verbatim into ``poses/cam<k>/`` (``load_scene``
converts BODY_25 to COCO-17), ``gt/cameras.json``, ``gt/joints3d.jsonl`` in SHELF15 (NaN for
invalid joints) and ``gt/identities.jsonl``: the GT actor of each detection entry, or -1.
Frame f of the scene is Shelf frame 300 + f.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm import skeleton
from pme_sfm.datasets import check_file, project_world, write_scene_folder
from pme_sfm.errors import InputError
from pme_sfm.options import Number, merge_options
from pme_sfm.scene import Camera, GroundTruth, frame_index_from_name, load_json

logger = logging.getLogger(__name__)

FIRST_SHELF_FRAME = 300
GT_LAYOUT = "SHELF15"
DETECTION_LAYOUT = "BODY25"

default_conf = {
    # A detection takes a GT person's id only if the median 2D distance over their common joints
    # is below this fraction of the person's projected height (rejects fragments / other people).
    "max_median_error_frac": 0.2,
    # ... and they share at least this many joints (detected with score > 0, GT valid).
    "min_common_joints": 4,
}
option_constraints = {"max_median_error_frac": Number(0, 10, low_open=True),
                      "min_common_joints": Number(1, 17, integer=True)}

def camera_name(index: str | int) -> str:
    """Scene name of calibration camera ``index`` (the detection folder's name)."""
    return f"cam{index}"


@dataclass
class ShelfCalibration:
    cameras: dict[str, Camera]
    cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]]  # R [3 x 3], t [3] metres


def read_calibration(path: str | Path) -> ShelfCalibration:
    """``calibration_4da.json`` -> PINHOLE cameras "cam0".. and world->camera poses."""
    path = Path(path)
    data = load_json(path, "the 4D-Association calibration, calibration_4da.json")
    if not isinstance(data, dict) or not data:
        raise InputError(f"{path}: expected an object of cameras {{\"0\": {{K, RT, imgSize}}, ...}}")
    cameras, poses = {}, {}
    for key in sorted(data, key=lambda k: (len(k), k)):
        entry = data[key]
        try:
            K = np.array(entry["K"], float).reshape(3, 3)
            RT = np.array(entry["RT"], float).reshape(3, 4)
            width, height = (int(v) for v in entry["imgSize"])
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{path}: camera {key!r}: expected K (9), RT (12), imgSize [w, h] "
                             f"({e})") from None
        if abs(K[0, 1]) > 1e-9:
            raise InputError(f"{path}: camera {key!r} has skew {K[0, 1]}; PINHOLE cannot represent it")
        name = camera_name(key)
        # The README: pixel centres at integers (OpenCV), as the scene wants: no shift.
        cameras[name] = Camera(name, "PINHOLE", width, height, [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        poses[name] = (RT[:, :3].copy(), RT[:, 3].copy())
    return ShelfCalibration(cameras, poses)


def read_gt(path: str | Path) -> dict[int, dict[int, np.ndarray]]:
    """``gt_4da.txt`` -> {frame: {actor id: [15 x 3] metres, NaN where not valid}}."""
    path = check_file(Path(path), "the Shelf GT, gt_4da.txt")
    tok = path.read_text().split()
    try:
        n_joints, n_frames = int(tok[0]), int(tok[1])
        if n_joints != len(skeleton.LAYOUTS[GT_LAYOUT]):
            raise InputError(f"{path}: header says {n_joints} joints; expected 15 (SHELF15)")
        out: dict[int, dict[int, np.ndarray]] = {}
        p = 2
        for frame in range(n_frames):
            n_people = int(tok[p])
            p += 1
            people = {}
            for _ in range(n_people):
                actor = int(tok[p])
                block = np.array(tok[p + 1:p + 1 + 4 * n_joints], float).reshape(4, n_joints)
                p += 1 + 4 * n_joints
                joints = block[:3].T.copy()
                joints[block[3] <= 0] = np.nan
                people[actor] = joints
            out[frame] = people
    except (IndexError, ValueError) as e:
        raise InputError(f"{path}: truncated or malformed (expected 'J F' then per frame n, then "
                         f"per person id + 4 x J numbers) ({e})") from None
    if p != len(tok):
        raise InputError(f"{path}: {len(tok) - p} unread values after {n_frames} frames")
    return out


def read_openpose_raw(path: str | Path) -> np.ndarray:
    """One OpenPose JSON file -> its people as stored [P x J x 3] (x, y, score), no reordering."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        people = [np.array(p["pose_keypoints_2d"], float).reshape(-1, 3) for p in data["people"]]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise InputError(f"{path}: expected OpenPose JSON with people[].pose_keypoints_2d ({e})") from None
    n = len(skeleton.LAYOUTS[DETECTION_LAYOUT])
    if any(len(p) != n for p in people):
        raise InputError(f"{path}: expected BODY_25 people ({n} keypoints each)")
    return np.stack(people) if people else np.zeros((0, n, 3))


def common_joints(layout_a: str, layout_b: str) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) of the joints two layouts share by name.

    Only exact names: SHELF15's bottom_head is not OpenPose's neck (35 px apart in the
    median on Shelf) and its pelvis is not BODY_25's mid_hip, so neither is paired.
    """
    a, b = skeleton.LAYOUTS[layout_a], skeleton.LAYOUTS[layout_b]
    pairs = [(i, b.index(name)) for i, name in enumerate(a) if name in b]
    return np.array([i for i, _ in pairs]), np.array([j for _, j in pairs])


def assign_identities(detections: np.ndarray, gt_px: dict[int, np.ndarray],
                      max_median_error_frac: float = 0.2, min_common_joints: int = 4,
                      det_layout: str = DETECTION_LAYOUT, gt_layout: str = GT_LAYOUT
                      ) -> tuple[np.ndarray, np.ndarray]:
    """GT id of each detection by Hungarian matching on the mean 2D joint distance.

    detections: [P x Jd x 3] (x, y, score; score 0 = missing) in ``det_layout``.
    gt_px: {id: [Jg x 2]} GT joints projected into the same image (NaN = missing).
    Returns (ids [P], -1 = no GT person; mean_error_px [P], NaN when unmatched).
    A pair is admissible only with >= ``min_common_joints`` shared joints and a median
    distance below ``max_median_error_frac`` x the person's projected height.
    """
    from scipy.optimize import linear_sum_assignment

    detections = np.asarray(detections, float)
    n_det, gt_ids = len(detections), list(gt_px)
    ids = np.full(n_det, -1, dtype=int)
    errors = np.full(n_det, np.nan)
    if n_det == 0 or not gt_ids:
        return ids, errors
    i_gt, i_det = common_joints(gt_layout, det_layout)
    mean_d = np.full((n_det, len(gt_ids)), np.inf)
    ok = np.zeros_like(mean_d, dtype=bool)
    for g, gid in enumerate(gt_ids):
        proj = np.asarray(gt_px[gid], float)
        height = np.nanmax(proj[:, 1]) - np.nanmin(proj[:, 1]) if np.isfinite(proj).any() else np.nan
        gt_xy = proj[i_gt]
        for d in range(n_det):
            det = detections[d, i_det]
            both = (det[:, 2] > 0) & np.isfinite(gt_xy).all(axis=1)
            if both.sum() < min_common_joints:
                continue
            dist = np.linalg.norm(det[both, :2] - gt_xy[both], axis=1)
            mean_d[d, g] = dist.mean()
            ok[d, g] = np.median(dist) < max_median_error_frac * height
    # Inadmissible pairs get a cost no admissible assignment can reach, then are dropped.
    big = 1e6 + (np.nanmax(mean_d[np.isfinite(mean_d)]) if np.isfinite(mean_d).any() else 0.0)
    cost = np.where(ok, mean_d, big)
    rows, cols = linear_sum_assignment(cost)
    for d, g in zip(rows, cols):
        if ok[d, g]:
            ids[d], errors[d] = gt_ids[g], mean_d[d, g]
    return ids, errors


def _in_image(px: np.ndarray, camera: Camera) -> np.ndarray:
    return ((px[:, 0] >= 0) & (px[:, 0] <= camera.width - 1)
            & (px[:, 1] >= 0) & (px[:, 1] <= camera.height - 1))


def convert(src: str | Path, out_dir: str | Path, conf: dict | None = None,
            overwrite: bool = False) -> Path:
    """Shelf source folder -> scene folder with gt/ (see the module docstring)."""
    from pme_sfm.progress import bar  # tqdm imported here, not by every command's parser

    conf = merge_options(conf, default_conf, "convert shelf", option_constraints)
    src = Path(src)
    if not src.is_dir():
        raise InputError(f"{src}: Shelf folder not found")
    calib = read_calibration(src / "calibration_4da.json")
    joints3d = read_gt(src / "gt_4da.txt")

    files: dict[str, Path] = {}
    identities: dict[tuple[str, int], np.ndarray] = {}
    errors_px, n_det, person_views, found = [], 0, 0, 0
    for name, camera in bar(calib.cameras.items(), desc="shelf cameras", leave=False):
        det_dir = src / "openpose" / name
        paths = sorted(det_dir.glob("*.json")) if det_dir.is_dir() else []
        if not paths:
            raise InputError(f"{det_dir}: no OpenPose JSON files for camera {name}")
        R, t = calib.cam_from_world[name]
        for path in paths:
            frame = frame_index_from_name(path)
            if frame not in joints3d:
                raise InputError(f"{path}: frame {frame} has no GT in {src / 'gt_4da.txt'}")
            files[f"poses/{name}/{path.name}"] = path
            dets = read_openpose_raw(path)
            gt_px = {}
            for actor, joints in joints3d[frame].items():
                px, _ = project_world(camera, R, t, joints)
                gt_px[actor] = px
                finite = np.isfinite(px).all(axis=1)
                # A GT person-view counts when most of its joints land in the image.
                if finite.any() and _in_image(px[finite], camera).mean() >= 0.5:
                    person_views += 1
            ids, err = assign_identities(dets, gt_px, conf["max_median_error_frac"],
                                         conf["min_common_joints"])
            identities[(name, frame)] = ids
            n_det += len(ids)
            found += int((ids >= 0).sum())
            errors_px += [e for e in err if np.isfinite(e)]

    stats = {
        "detections": n_det,
        "detections_with_gt_id": found,
        "gt_person_views_in_image": person_views,
        "gt_person_views_found_frac": round(found / max(person_views, 1), 4),
        "median_person_error_px": round(float(np.median(errors_px)), 2) if errors_px else None,
    }
    logger.info("shelf identities: %d of %d detections got a GT id; %.1f%% of %d GT person-views "
                "found; median per-person joint error %.1f px", found, n_det,
                100 * stats["gt_person_views_found_frac"], person_views,
                stats["median_person_error_px"] or float("nan"))
    gt = GroundTruth(
        cam_from_world=calib.cam_from_world, joints3d=joints3d, identities=identities,
        joint_layout=GT_LAYOUT,
        info={"dataset": "shelf", "first_source_frame": FIRST_SHELF_FRAME,
              "evaluated_actors": [0, 1, 2], "evaluated_joints": list(range(14)),
              "identity_matching": {**conf, **stats}})
    return write_scene_folder(out_dir, calib.cameras, gt=gt, files=files, overwrite=overwrite)
