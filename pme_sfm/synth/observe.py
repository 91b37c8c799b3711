"""What a 2D pose detector reports: projection, visibility, occlusion, noise, dropouts, outliers,
spurious detections and OpenPose-like scores (pure numpy, no I/O).

Pixel coordinates are OpenCV's (centre of the top-left pixel at (0, 0)). Missing joints are
(0, 0, 0) like OpenPose writes them.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pme_sfm.scene import Camera
from pme_sfm.skeleton import FACE_JOINTS, JOINT_INDEX, NUM_JOINTS

# Relative 2D noise per COCO-17 joint (RMS over the 17 = 1): wrists, ankles and hips are the
# worst-localised body joints of bottom-up detectors, the face the best.
_NOISE_SCALE = np.array([0.7, 0.7, 0.7, 0.8, 0.8,      # nose, eyes, ears
                         0.9, 0.9, 1.1, 1.1, 1.6, 1.6,  # shoulders, elbows, wrists
                         1.3, 1.3, 1.1, 1.1, 1.5, 1.5])  # hips, knees, ankles
JOINT_NOISE_SCALE = _NOISE_SCALE / np.sqrt(np.mean(_NOISE_SCALE ** 2))

# Per-joint observation flags (what happened to a GT joint in one view).
NOT_VISIBLE = 0      # behind the camera, out of the image, or the person was not detected
CLEAN = 1            # Gaussian noise only
OCCLUDED = 2         # behind another person: degraded (more noise, low score)
OCCLUDED_DROPPED = 3  # behind another person: not reported
DROPOUT = 4          # visible but not reported (score 0)
LOW_SCORE = 5        # reported with a low score and more noise
OUTLIER = 6          # displaced by tens of pixels
SELF_HIDDEN = 7      # face joints of a person seen from behind: not reported

_LEFT = np.array([n.startswith("l_") for n in (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder", "l_elbow", "r_elbow",
    "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle")])
_RIGHT = np.array([i not in (0,) and not _LEFT[i] for i in range(NUM_JOINTS)])
_GROUPS = {  # joint groups a spurious fragment is made of
    "left_arm": ("l_shoulder", "l_elbow", "l_wrist"),
    "right_arm": ("r_shoulder", "r_elbow", "r_wrist"),
    "legs": ("l_hip", "r_hip", "l_knee", "r_knee", "l_ankle", "r_ankle"),
    "upper": ("nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder"),
}


@dataclass
class CameraObservations:
    """Detections of the GT people in one camera, arrays over [F x P]."""

    keypoints: np.ndarray       # [F x P x 17 x 3] (x, y, score); score 0 = missing
    detected: np.ndarray        # [F x P] bool
    flags: np.ndarray           # [F x P x 17] int, see the flag constants
    occluded_fraction: np.ndarray  # [F x P] share of the in-image joints hidden by others
    occluder: np.ndarray        # [F x P] GT id of the main occluder, -1 = none
    view_angle_rad: np.ndarray  # [F x P] camera direction relative to the person's facing (0 = front)
    clean_px: np.ndarray        # [F x P x 17 x 2] noise-free projections (for fragments and tests)


def segment_distance(p0, p1, q0, q1) -> np.ndarray:
    """Shortest distance between segments p0-p1 and q0-q1 (arrays [... x 3], broadcast)."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = np.einsum("...i,...i", d1, d1)
    e = np.einsum("...i,...i", d2, d2)
    b = np.einsum("...i,...i", d1, d2)
    c = np.einsum("...i,...i", d1, r)
    f = np.einsum("...i,...i", d2, r)
    denom = a * e - b * b
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.maximum(denom, 1e-12), 0, 1), 0.0)
    t = (b * s + f) / np.maximum(e, 1e-12)
    s = np.where(t < 0, np.clip(-c / np.maximum(a, 1e-12), 0, 1),
                 np.where(t > 1, np.clip((b - c) / np.maximum(a, 1e-12), 0, 1), s))
    t = np.clip(t, 0, 1)
    diff = (p0 + s[..., None] * d1) - (q0 + t[..., None] * d2)
    return np.linalg.norm(diff, axis=-1)


def occlusion(center_world: np.ndarray, joints: np.ndarray, caps_a: np.ndarray, caps_b: np.ndarray,
              radii: np.ndarray, margin_m: float = 0.12, max_block: int = 1 << 20):
    """Which joints another person's body hides from a camera at ``center_world``.

    joints [F x P x 17 x 3], capsules [F x P x S x 3] and radii [P x S]: a joint is occluded when
    the ray from the camera to it (stopped ``margin_m`` short, so touching is not hiding) passes
    within a capsule radius of another person. Returns (occluded [F x P x 17] bool,
    occluder [F x P x 17] GT index of the nearest hiding person or -1).

    Only the (person, other person) pairs where a ray passes the other's bounding sphere are tested
    capsule by capsule (in a crowd of 200 almost none are), in blocks of about ``max_block`` numbers.
    """
    F, P = joints.shape[:2]
    occluded = np.zeros((F, P, NUM_JOINTS), bool)
    occluder = np.full((F, P, NUM_JOINTS), -1)
    if P < 2:
        return occluded, occluder
    ray = joints - center_world
    length = np.linalg.norm(ray, axis=-1, keepdims=True)
    end = center_world + ray * np.clip(1 - margin_m / np.maximum(length, 1e-9), 0, 1)
    frame_step = max(1, max_block // (P * NUM_JOINTS * P))
    pair_step = max(1, max_block // (NUM_JOINTS * caps_a.shape[2]))
    for f0 in range(0, F, frame_step):
        sl = slice(f0, f0 + frame_step)
        ff, pp, qq = np.nonzero(_near_pairs(center_world, end[sl], caps_a[sl], caps_b[sl], radii))
        hit_q = np.zeros(end[sl].shape[:3] + (P,), bool)                       # [f x P x 17 x Q]
        for k in range(0, len(ff), pair_step):
            f, p, q = ff[k:k + pair_step], pp[k:k + pair_step], qq[k:k + pair_step]
            d = segment_distance(center_world, end[sl][f, p][:, :, None],       # [n x 17 x 1]
                                 caps_a[sl][f, q][:, None], caps_b[sl][f, q][:, None])  # [n x 1 x S]
            hit_q[f, p, :, q] = (d < radii[q][:, None]).any(-1)                # [n x 17]
        occluded[sl] = hit_q.any(-1)
        # the occluder nearest to the camera is the one that shows in the bounding box
        depth = np.linalg.norm(caps_a[sl].mean(-2) - center_world, axis=-1)  # [f x Q]
        score = np.where(hit_q, -depth[:, None, None, :], -np.inf)
        occluder[sl] = np.where(occluded[sl], np.argmax(score, -1), -1)
    return occluded, occluder


def _near_pairs(center: np.ndarray, end: np.ndarray, caps_a: np.ndarray, caps_b: np.ndarray,
                radii: np.ndarray) -> np.ndarray:
    """[f x P x Q] True where one of person p's joint rays (camera -> end [f x P x 17 x 3]) passes
    within person q's bounding sphere (q != p): the only pairs where q can hide a joint of p."""
    mid = 0.5 * (caps_a.mean(-2) + caps_b.mean(-2))                              # [f x Q x 3]
    reach = np.maximum(np.linalg.norm(caps_a - mid[:, :, None], axis=-1),
                       np.linalg.norm(caps_b - mid[:, :, None], axis=-1)) + radii  # [f x Q x S]
    reach = reach.max(-1) * (1 + 1e-6) + 1e-6                                    # a margin for rounding
    v = end - center                                                             # [f x P x 17 x 3]
    w = mid - center                                                             # [f x Q x 3]
    t = np.clip(np.einsum("fpjc,fqc->fpjq", v, w)
                / np.maximum(np.einsum("fpjc,fpjc->fpj", v, v), 1e-12)[..., None], 0, 1)
    gap = np.linalg.norm(w[:, None, None] - t[..., None] * v[:, :, :, None], axis=-1)  # [f x P x 17 x Q]
    near = (gap <= reach[:, None, None]).any(2)
    near &= ~np.eye(near.shape[1], dtype=bool)
    return near


def project_points(camera: Camera, R: np.ndarray, t: np.ndarray, points_world: np.ndarray):
    """Pixels [... x 2] and a validity mask [...] (in front of the camera, inside the image).

    Points far outside the field of view are invalid before distortion is applied, because
    polynomial distortion folds back there and would put them inside the image.
    """
    shape = points_world.shape[:-1]
    pc = points_world.reshape(-1, 3) @ R.T + t
    z = pc[:, 2]
    front = z > 0.1
    zs = np.where(front, z, 1.0)
    K = camera.K
    xn, yn = pc[:, 0] / zs, pc[:, 1] / zs
    lim_x = 1.3 * max(K[0, 2], camera.width - K[0, 2]) / K[0, 0]
    lim_y = 1.3 * max(K[1, 2], camera.height - K[1, 2]) / K[1, 1]
    in_fov = front & (np.abs(xn) < lim_x) & (np.abs(yn) < lim_y)
    px = np.zeros((len(pc), 2))
    if in_fov.any():
        px[in_fov] = camera.project(pc[in_fov])
    inside = in_fov & (px[:, 0] >= 0) & (px[:, 0] <= camera.width - 1) & (px[:, 1] >= 0) \
        & (px[:, 1] <= camera.height - 1)
    return px.reshape(shape + (2,)), inside.reshape(shape), z.reshape(shape)


def observe_camera(camera: Camera, R: np.ndarray, t: np.ndarray, joints: np.ndarray,
                   heading_rad: np.ndarray, head_yaw_rad: np.ndarray, capsules, rng: np.random.Generator,
                   noise_px: float = 2.5, noise_ref_height_px: float = 400.0,
                   noise_size_exponent: float = 0.5,
                   occluded_drop_prob: float = 0.6, dropout_rate: float = 0.03, low_score_rate: float = 0.05,
                   outlier_rate: float = 0.005, outlier_px=(20.0, 80.0), min_visible_joints: int = 6,
                   min_height_px: float = 40.0, miss_rate: float = 0.02,
                   max_occluded_fraction: float = 0.75) -> CameraObservations:
    """Simulate the detector's output for every GT person and frame of one camera.

    joints [F x P x 17 x 3] world metres; heading / head yaw [F x P]; capsules from
    ``people.body_capsules``. Noise sigma per joint = noise_px x JOINT_NOISE_SCALE x
    (person height / noise_ref_height_px) ** noise_size_exponent (bigger people, bigger errors).
    """
    center = -R.T @ t
    px, inside, _ = project_points(camera, R, t, joints)
    occ, occ_by = occlusion(center, joints, *capsules)
    flags = np.where(inside, CLEAN, NOT_VISIBLE)
    flags, far_side = _self_occlusion(flags, center, joints, heading_rad, head_yaw_rad)
    flags = np.where((flags == CLEAN) & occ, OCCLUDED, flags)
    flags, detected, occluded_fraction, height_px = _detect_people(
        flags, px, inside, rng, min_visible_joints, min_height_px, max_occluded_fraction, miss_rate)
    flags = _degrade_joints(flags, rng, occluded_drop_prob, dropout_rate, low_score_rate, outlier_rate)
    noise, sigma = _joint_errors(flags, height_px, far_side, rng, noise_px, noise_ref_height_px,
                                 noise_size_exponent, outlier_px)
    xy = px + noise
    xy[..., 0] = np.clip(xy[..., 0], 0, camera.width - 1)
    xy[..., 1] = np.clip(xy[..., 1], 0, camera.height - 1)
    score = _scores(flags, noise, sigma, far_side, rng)
    reported = np.isin(flags, (CLEAN, OCCLUDED, LOW_SCORE, OUTLIER))
    keypoints = np.where(reported[..., None], np.concatenate([xy, score[..., None]], -1), 0.0)
    return CameraObservations(keypoints=keypoints, detected=detected, flags=flags,
                              occluded_fraction=occluded_fraction, occluder=_main_occluder(occ_by, flags),
                              view_angle_rad=_view_angle(center, joints, heading_rad), clean_px=px)


def _self_occlusion(flags: np.ndarray, center: np.ndarray, joints: np.ndarray, heading_rad: np.ndarray,
                    head_yaw_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face joints of people seen from behind become SELF_HIDDEN; also returns which joints are on the far
    side of a person seen side-on [F x P x 17] (partly self-occluded: less certain)."""
    # people seen from behind: the detector reports no eyes and nose
    to_cam = center[:2] - joints[..., JOINT_INDEX["nose"], :2]                    # [F x P x 2]
    to_cam_ang = np.arctan2(to_cam[..., 1], to_cam[..., 0])
    head_facing = np.cos(to_cam_ang - head_yaw_rad)
    back = (head_facing < -0.3)[..., None] & np.isin(np.arange(NUM_JOINTS), FACE_JOINTS[:3])
    flags = np.where((flags == CLEAN) & back, SELF_HIDDEN, flags)
    # the far-side limbs of a person seen side-on are partly self-occluded: less certain
    side = np.sin(to_cam_ang - heading_rad)[..., None]                            # + = camera on the left
    far_side = ((side < -0.5) & _LEFT) | ((side > 0.5) & _RIGHT)
    return flags, far_side


def _detect_people(flags: np.ndarray, px: np.ndarray, inside: np.ndarray, rng: np.random.Generator,
                   min_visible_joints: int, min_height_px: float, max_occluded_fraction: float,
                   miss_rate: float):
    """Which people the detector finds [F x P]: enough clean joints, tall enough, not hidden too much, not
    missed at random. Returns (flags with the undetected people NOT_VISIBLE, detected, occluded fraction,
    height in pixels [F x P])."""
    F, P = flags.shape[:2]
    visible = flags == CLEAN
    n_in = np.maximum((flags != NOT_VISIBLE).sum(-1), 1)
    occluded_fraction = (flags == OCCLUDED).sum(-1) / n_in
    top = np.where(inside, px[..., 1], np.inf).min(-1)
    bottom = np.where(inside, px[..., 1], -np.inf).max(-1)
    height_px = np.where(inside.any(-1), bottom - top, 0.0)
    detected = ((visible.sum(-1) >= min_visible_joints) & (height_px >= min_height_px)
                & (occluded_fraction <= max_occluded_fraction) & (rng.random((F, P)) >= miss_rate))
    flags = np.where(detected[..., None], flags, NOT_VISIBLE)
    return flags, detected, occluded_fraction, height_px


def _degrade_joints(flags: np.ndarray, rng: np.random.Generator, occluded_drop_prob: float,
                    dropout_rate: float, low_score_rate: float, outlier_rate: float) -> np.ndarray:
    """Occluded joints dropped at random; clean joints turned into dropouts, low scores or outliers."""
    shape = flags.shape
    u = rng.random(shape)
    drop_occ = (flags == OCCLUDED) & (rng.random(shape) < occluded_drop_prob)
    flags = np.where(drop_occ, OCCLUDED_DROPPED, flags)
    clean = flags == CLEAN
    flags = np.where(clean & (u < dropout_rate), DROPOUT, flags)
    flags = np.where(clean & (u >= dropout_rate) & (u < dropout_rate + low_score_rate), LOW_SCORE, flags)
    flags = np.where(clean & (u >= dropout_rate + low_score_rate)
                     & (u < dropout_rate + low_score_rate + outlier_rate), OUTLIER, flags)
    return flags


def _joint_errors(flags: np.ndarray, height_px: np.ndarray, far_side: np.ndarray, rng: np.random.Generator,
                  noise_px: float, noise_ref_height_px: float, noise_size_exponent: float, outlier_px):
    """2D errors [F x P x 17 x 2]: Gaussian with the per-joint sigma [F x P x 17] (larger for big people, far
    sides, occluded and low-score joints), outliers displaced by outlier_px in a random direction."""
    F, P = flags.shape[:2]
    size = np.clip(height_px / noise_ref_height_px, 0.25, 4.0) ** noise_size_exponent    # [F x P]
    sigma = noise_px * JOINT_NOISE_SCALE * size[..., None] * np.where(far_side, 1.3, 1.0)
    sigma = sigma * np.select([flags == OCCLUDED, flags == LOW_SCORE], [3.0, 2.0], 1.0)
    noise = rng.standard_normal((F, P, NUM_JOINTS, 2)) * sigma[..., None]
    ang = rng.uniform(0, 2 * np.pi, (F, P, NUM_JOINTS))
    jump = rng.uniform(*outlier_px, (F, P, NUM_JOINTS))
    noise = np.where((flags == OUTLIER)[..., None],
                     np.stack([np.cos(ang), np.sin(ang)], -1) * jump[..., None], noise)
    return noise, sigma


def _scores(flags: np.ndarray, noise: np.ndarray, sigma: np.ndarray, far_side: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:
    """OpenPose-like confidences [F x P x 17]: high for clean joints, falling with the error, low when
    degraded."""
    F, P = flags.shape[:2]
    err = np.linalg.norm(noise, axis=-1) / np.maximum(sigma, 1e-9)
    score = np.clip(0.9 - 0.05 * err ** 2 + 0.06 * rng.standard_normal((F, P, NUM_JOINTS))
                    - 0.12 * far_side, 0.3, 0.99)
    score = np.where(flags == OCCLUDED, rng.uniform(0.05, 0.45, score.shape), score)
    score = np.where(flags == LOW_SCORE, rng.uniform(0.05, 0.3, score.shape), score)
    score = np.where(flags == OUTLIER, rng.uniform(0.2, 0.7, score.shape), score)
    return score


def _main_occluder(occluder_by_joint: np.ndarray, flags: np.ndarray) -> np.ndarray:
    """GT id [F x P] of the person hiding most of each one's joints, -1 = none."""
    F, P = flags.shape[:2]
    occluder = np.full((F, P), -1)
    counts = np.stack([(occluder_by_joint == q) & np.isin(flags, (OCCLUDED, OCCLUDED_DROPPED))
                       for q in range(P)], -1).sum(-2)                         # [F x P x Q]
    return np.where(counts.max(-1) > 0, counts.argmax(-1), occluder)


def _view_angle(center: np.ndarray, joints: np.ndarray, heading_rad: np.ndarray) -> np.ndarray:
    """The camera's direction relative to each person's facing [F x P] (0 = seen from the front)."""
    pelvis = joints[..., [JOINT_INDEX["l_hip"], JOINT_INDEX["r_hip"]], :2].mean(-2)
    d = center[:2] - pelvis
    view = np.arctan2(d[..., 1], d[..., 0]) - heading_rad
    return (view + np.pi) % (2 * np.pi) - np.pi


def spurious_detections(obs: CameraObservations, camera: Camera, rate_per_frame: float,
                        rng: np.random.Generator, noise_px: float = 2.5) -> list[tuple[int, np.ndarray, int]]:
    """False detections: fragments of a detected person (a limb group split off by the
    part grouping, slightly displaced) and ghosts (a person-shaped pattern elsewhere in the image,
    like a reflection or a poster). Returns [(frame, keypoints [17 x 3], parent GT id or -1)]."""
    F, P = obs.detected.shape
    out = []
    counts = rng.poisson(rate_per_frame, F)
    for f in np.flatnonzero(counts):
        for _ in range(counts[f]):
            seen = np.flatnonzero(obs.detected[f])
            kp = np.zeros((NUM_JOINTS, 3))
            if len(seen) and rng.random() < 0.6:
                parent = int(seen[rng.integers(len(seen))])
                group = list(_GROUPS)[rng.integers(len(_GROUPS))]
                idx = [JOINT_INDEX[n] for n in _GROUPS[group]]
                src = obs.clean_px[f, parent, idx]
                xy = src + rng.normal(0, 8.0, 2) + rng.normal(0, 3 * noise_px, (len(idx), 2))
                kp[idx, :2] = xy
                kp[idx, 2] = rng.uniform(0.1, 0.5, len(idx))
            else:
                parent = -1
                ff, pp = np.nonzero(obs.detected)
                if not len(ff):
                    continue
                k = rng.integers(len(ff))
                src = obs.clean_px[ff[k], pp[k]]
                keep = (obs.flags[ff[k], pp[k]] != NOT_VISIBLE) & (rng.random(NUM_JOINTS) < 0.75)
                centre = src[keep].mean(0) if keep.any() else src.mean(0)
                scale = rng.uniform(0.6, 1.1)
                target = rng.uniform([0, 0], [camera.width - 1, camera.height - 1])
                xy = (src - centre) * scale + target + rng.normal(0, 3 * noise_px, src.shape)
                kp[:, :2] = xy
                kp[:, 2] = rng.uniform(0.05, 0.4, NUM_JOINTS)
                kp[~keep] = 0
            inside = ((kp[:, 0] >= 0) & (kp[:, 0] <= camera.width - 1) & (kp[:, 1] >= 0)
                      & (kp[:, 1] <= camera.height - 1))
            kp[~inside] = 0
            if (kp[:, 2] > 0).sum() >= 2:
                out.append((int(f), kp, parent))
    return out
