"""People with anthropometric proportions walking, turning, standing and gesturing on the floor.

World frame: z up, floor at z = 0, metres. Everything here is pure numpy (no I/O).

Segment lengths are fractions of stature from the classic segment tables (Drillis & Contini 1966,
as tabulated by Winter, *Biomechanics and Motor Control of Human Movement*): shoulder height 0.818 H,
hip (joint centre) 0.530 H, knee 0.285 H, ankle 0.039 H, upper arm 0.186 H, forearm 0.146 H,
biacromial width 0.259 H. Each person gets its own stature and a few percent of independent
variation per segment, so bone-length ratios are not identical across people.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pme_sfm.skeleton import JOINT_INDEX, NUM_JOINTS

# Fractions of stature (see module docstring); "*_half" are half widths between joint centres.
PROPORTIONS = {
    "ankle_height": 0.039,
    "shank": 0.246,           # knee - ankle (the "lower leg" whose length fixes metric scale)
    "thigh": 0.245,           # hip - knee
    "torso": 0.288,           # hip height to shoulder height
    "head": 0.107,            # shoulder height to head centre
    "upper_arm": 0.186,
    "forearm": 0.146,
    "shoulder_half": 0.129,
    "hip_half": 0.065,        # 2D detectors put COCO hips a little wider than the joint centres
    "nose_forward": 0.055,
    "eye_forward": 0.045,
    "eye_half": 0.018,
    "ear_half": 0.042,
}

# Capsules (segment + radius in metres at 1.75 m stature) that make a body opaque for occlusion.
_CAPSULES = (
    (("l_hip", "r_hip"), ("l_shoulder", "r_shoulder"), 0.14),   # torso: mid-hip to mid-shoulder
    (("l_shoulder",), ("r_shoulder",), 0.07),
    (("l_hip",), ("r_hip",), 0.08),
    (("l_shoulder",), ("l_elbow",), 0.05), (("r_shoulder",), ("r_elbow",), 0.05),
    (("l_elbow",), ("l_wrist",), 0.04), (("r_elbow",), ("r_wrist",), 0.04),
    (("l_hip",), ("l_knee",), 0.08), (("r_hip",), ("r_knee",), 0.08),
    (("l_knee",), ("l_ankle",), 0.055), (("r_knee",), ("r_ankle",), 0.055),
    (("l_shoulder", "r_shoulder"), ("l_ear", "r_ear"), 0.10),    # neck + head
)
CAPSULE_RADII_M = np.array([c[2] for c in _CAPSULES])


@dataclass
class Body:
    """One person's fixed body: stature and segment lengths in metres."""

    stature_m: float
    segments_m: dict[str, float]

    @property
    def lower_leg_m(self) -> float:
        return self.segments_m["shank"]


@dataclass
class Motion:
    """Per-frame state of all people, arrays over [F x P]."""

    position_xy: np.ndarray      # [F x P x 2] pelvis on the floor, metres
    heading_rad: np.ndarray      # [F x P] body facing direction (0 = +x, counter-clockwise)
    head_yaw_rad: np.ndarray     # [F x P] head direction
    gait_phase_rad: np.ndarray   # [F x P]
    gait_amount: np.ndarray      # [F x P] 0 = standing, 1 = brisk walk
    arm_elevation_rad: np.ndarray  # [F x P x 2] (left, right): 0 hanging, + forward/up, - back
    arm_azimuth_rad: np.ndarray    # [F x P x 2] 0 = sagittal plane, + outward
    elbow_flex_rad: np.ndarray     # [F x P x 2]


def sample_bodies(num_people: int, stature_range_m, rng: np.random.Generator,
                  segment_variation: float = 0.03) -> list[Body]:
    """Statures uniform in the range; each segment its stature fraction x (1 + N(0, variation)), within +-10%."""
    lo, hi = stature_range_m
    bodies = []
    for _ in range(num_people):
        stature = float(rng.uniform(lo, hi))
        seg = {k: v * stature * float(np.clip(1 + segment_variation * rng.standard_normal(), 0.9, 1.1))
               for k, v in PROPORTIONS.items()}
        bodies.append(Body(stature_m=stature, segments_m=seg))
    return bodies


def _wrap(a):
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def simulate_motion(num_people: int, num_frames: int, fps: float, area_size_m, rng: np.random.Generator,
                    bodies: list[Body], walk_speed_mps=(0.7, 1.4), standing_fraction: float = 0.25,
                    pause_prob: float = 0.3, meet_prob: float = 0.3, personal_space_m: float = 0.6,
                    min_separation_m: float = 0.4, gesture_prob: float = 0.6) -> Motion:
    """Smooth paths inside the area: walkers steer between waypoints (some of them next to
    another person, so people meet and cross), pause and gesture; standers stay put, turn to
    face others and gesture. A soft personal-space force and a hard minimum separation keep
    bodies from interpenetrating while letting them come close."""
    dt = 1.0 / fps
    half = np.asarray(area_size_m, float) / 2
    crowd = _start_crowd(num_people, half, bodies, rng, walk_speed_mps, standing_fraction, min_separation_m)
    gestures = _Gestures.sample(num_people, gesture_prob, rng)
    out = {k: [] for k in ("pos", "heading", "head", "phase", "amount")}
    for _ in range(num_frames):
        moving = _next_waypoints(crowd, half, dt, pause_prob, meet_prob, rng)
        _step_positions(crowd, moving, half, dt, personal_space_m, min_separation_m)
        spd = _turn(crowd, moving, dt, rng)
        amount = np.clip(spd / 1.2, 0, 1)
        # one gait cycle (two steps) covers ~1.6 leg lengths
        crowd.phase = (crowd.phase + 2 * np.pi * spd / (1.6 * crowd.leg) * dt) % (2 * np.pi)
        out["pos"].append(crowd.pos.copy())
        out["heading"].append(crowd.heading.copy())
        out["head"].append(_wrap(crowd.heading + crowd.head_offset))
        out["phase"].append(crowd.phase.copy())
        out["amount"].append(amount)

    amount = np.array(out["amount"])
    phase_arr = np.array(out["phase"])
    elevation, azimuth, flex = gestures.arm_angles(amount, phase_arr, fps)
    return Motion(position_xy=np.array(out["pos"]), heading_rad=np.array(out["heading"]),
                  head_yaw_rad=np.array(out["head"]), gait_phase_rad=phase_arr, gait_amount=amount,
                  arm_elevation_rad=elevation, arm_azimuth_rad=azimuth, elbow_flex_rad=flex)


@dataclass
class _Crowd:
    """The people's walking state between frames, arrays over [P] (positions, velocities [P x 2])."""

    pos: np.ndarray              # [P x 2] pelvis on the floor
    vel: np.ndarray              # [P x 2]
    target: np.ndarray           # [P x 2] the next waypoint
    pause_left: np.ndarray       # [P] seconds left standing (inf for standers)
    heading: np.ndarray          # [P]
    face_target: np.ndarray      # [P] the direction a standing person turns to
    head_offset_target: np.ndarray
    head_offset: np.ndarray
    phase: np.ndarray            # [P] gait phase
    standers: np.ndarray         # [P] bool, fixed
    speed: np.ndarray            # [P] walking speed, fixed
    leg: np.ndarray              # [P] thigh + shank, fixed


def _random_point(rng: np.random.Generator, half: np.ndarray) -> np.ndarray:
    """A uniform point [2] of the area [-half, half]."""
    return rng.uniform(-half, half)


def _start_crowd(P: int, half: np.ndarray, bodies: list[Body], rng: np.random.Generator, walk_speed_mps,
                 standing_fraction: float, min_separation_m: float) -> _Crowd:
    """Start positions spread apart, who stands, speeds, headings, first waypoints and gait phases."""
    pos = np.array([_random_point(rng, half) for _ in range(P)]).reshape(P, 2)
    for _ in range(200):  # spread the start positions apart
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(P) * 1e9
        i, j = np.unravel_index(np.argmin(d), d.shape)
        if d[i, j] >= 2 * min_separation_m:
            break
        pos[i] = _random_point(rng, half)
    standers = rng.random(P) < standing_fraction
    speed = rng.uniform(*walk_speed_mps, size=P)
    heading = rng.uniform(-np.pi, np.pi, P)
    target = np.array([_random_point(rng, half) for _ in range(P)]).reshape(P, 2)
    face_target = rng.uniform(-np.pi, np.pi, P)
    phase = rng.uniform(0, 2 * np.pi, P)
    return _Crowd(pos=pos, vel=np.zeros((P, 2)), target=target, pause_left=np.where(standers, np.inf, 0.0),
                  heading=heading, face_target=face_target, head_offset_target=np.zeros(P),
                  head_offset=np.zeros(P), phase=phase, standers=standers, speed=speed,
                  leg=np.array([b.segments_m["thigh"] + b.segments_m["shank"] for b in bodies]))


def _next_waypoints(crowd: _Crowd, half: np.ndarray, dt: float, pause_prob: float, meet_prob: float,
                    rng: np.random.Generator) -> np.ndarray:
    """At a reached waypoint: maybe pause (stand, turn to someone), and pick the next waypoint (maybe next to
    another person). Counts the pauses down; returns who walks this frame [P] bool."""
    P = len(crowd.pos)
    moving = crowd.pause_left <= 0
    to_target = crowd.target - crowd.pos
    dist = np.linalg.norm(to_target, axis=1)
    for p in np.flatnonzero(moving & (dist < 0.3)):
        if rng.random() < pause_prob:
            crowd.pause_left[p] = rng.uniform(1.0, 4.0)
        others = [q for q in range(P) if q != p]
        if others and rng.random() < meet_prob:
            q = others[rng.integers(len(others))]
            ang = rng.uniform(0, 2 * np.pi)
            crowd.target[p] = np.clip(crowd.pos[q] + 0.8 * np.array([np.cos(ang), np.sin(ang)]), -half, half)
        else:
            crowd.target[p] = _random_point(rng, half)
    crowd.pause_left[~crowd.standers] -= dt
    return crowd.pause_left <= 0


def _step_positions(crowd: _Crowd, moving: np.ndarray, half: np.ndarray, dt: float, personal_space_m: float,
                    min_separation_m: float) -> None:
    """Steer the walkers to their waypoints, away from close people, then keep bodies apart and in the area."""
    P = len(crowd.pos)
    pos = crowd.pos
    to_target = crowd.target - pos
    dist = np.linalg.norm(to_target, axis=1, keepdims=True)
    desired = np.where(moving[:, None], crowd.speed[:, None] * to_target / np.maximum(dist, 1e-6)
                       * np.clip(dist / 0.5, 0.3, 1.0), 0.0)
    # personal space: steer away from close people (stronger the closer)
    diff = pos[:, None] - pos[None]
    d = np.linalg.norm(diff, axis=-1) + np.eye(P) * 1e9
    push = np.clip((personal_space_m - d) / personal_space_m, 0, None)[..., None] * diff / d[..., None]
    desired = desired + 0.8 * push.sum(axis=1) * moving[:, None]
    crowd.vel += (desired - crowd.vel) * min(1.0, 2.5 * dt)  # ~0.4 s velocity time constant = smooth paths
    pos = pos + crowd.vel * dt
    # hard separation: bodies never overlap
    for _ in range(3):
        diff = pos[:, None] - pos[None]
        d = np.linalg.norm(diff, axis=-1) + np.eye(P) * 1e9
        overlap = np.clip(min_separation_m - d, 0, None)[..., None] * diff / d[..., None]
        pos = pos + 0.5 * overlap.sum(axis=1)
    crowd.pos = np.clip(pos, -half - 0.5, half + 0.5)


def _turn(crowd: _Crowd, moving: np.ndarray, dt: float, rng: np.random.Generator) -> np.ndarray:
    """Headings: walkers face where they go, pausing / standing people face someone; heads glance aside.
    Returns the speeds [P]."""
    P = len(crowd.pos)
    pos, vel = crowd.pos, crowd.vel
    spd = np.linalg.norm(vel, axis=1)
    for p in range(P):
        if not moving[p] and rng.random() < dt / 2.0:  # re-pick whom to face every ~2 s
            others = [q for q in range(P) if q != p]
            if others and rng.random() < 0.7:
                q = min(others, key=lambda q: np.linalg.norm(pos[q] - pos[p]))
                crowd.face_target[p] = np.arctan2(*(pos[q] - pos[p])[::-1])
            else:
                crowd.face_target[p] = rng.uniform(-np.pi, np.pi)
        if rng.random() < dt / 1.5:
            crowd.head_offset_target[p] = rng.uniform(-0.8, 0.8) * (rng.random() < 0.5)
    want = np.where(spd > 0.25, np.arctan2(vel[:, 1], vel[:, 0]), crowd.face_target)
    max_turn = np.where(spd > 0.25, 3.0, 1.5) * dt
    crowd.heading = _wrap(crowd.heading + np.clip(_wrap(want - crowd.heading), -max_turn, max_turn))
    crowd.head_offset += (crowd.head_offset_target - crowd.head_offset) * min(1.0, 3 * dt)
    return spd


@dataclass
class _Gestures:
    """Per person and arm [P x 2], sinusoidal raises during random windows."""

    freq: np.ndarray
    phase: np.ndarray
    amp: np.ndarray              # 0 for an arm that never gestures
    azimuth: np.ndarray
    flex: np.ndarray

    @classmethod
    def sample(cls, P: int, gesture_prob: float, rng: np.random.Generator) -> "_Gestures":
        """Random frequencies, phases, amplitudes, azimuths and elbow flexions."""
        freq = rng.uniform(0.15, 0.5, (P, 2))
        phase = rng.uniform(0, 2 * np.pi, (P, 2))
        amp = rng.uniform(0.6, 1.9, (P, 2)) * (rng.random((P, 2)) < gesture_prob)
        azimuth = rng.uniform(-0.2, 1.2, (P, 2))
        flex = rng.uniform(0.3, 1.6, (P, 2))
        return cls(freq, phase, amp, azimuth, flex)

    def arm_angles(self, amount: np.ndarray, phase: np.ndarray, fps: float):
        """Arm elevation, azimuth and elbow flexion [F x P x 2]: a swing while walking, gestures while still.
        amount and phase [F x P] are the gait's."""
        F = len(amount)
        t = np.arange(F)[:, None, None] / fps
        gesture = np.maximum(0, np.sin(2 * np.pi * self.freq * t + self.phase)) ** 2  # [F x P x 2]
        still = (1 - amount)[..., None]
        swing = 0.35 * amount[..., None] * np.stack([-np.sin(phase), np.sin(phase)], -1)
        elevation = swing + still * self.amp * gesture
        azimuth = 0.12 + still * self.azimuth * gesture
        flex = 0.25 + 0.2 * amount[..., None] + still * self.flex * gesture
        return elevation, azimuth, flex


def pose_joints(motion: Motion, bodies: list[Body]) -> np.ndarray:
    """COCO-17 joints in the world frame [F x P x 17 x 3] (metres) from the motion state."""
    F, P = motion.heading_rad.shape
    seg = {k: np.array([b.segments_m[k] for b in bodies]) for k in PROPORTIONS}  # [P] each
    z = np.array([0.0, 0.0, 1.0])
    th = motion.heading_rad
    fwd = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)], -1)       # [F x P x 3]
    left = np.stack([-np.sin(th), np.cos(th), np.zeros_like(th)], -1)
    a = motion.gait_amount
    phi = motion.gait_phase_rad
    hip_height = seg["ankle_height"] + seg["thigh"] + seg["shank"]
    bob = 0.02 * a * (1 - np.cos(2 * phi)) / 2  # the pelvis dips at double-support
    pelvis = np.concatenate([motion.position_xy, (hip_height - bob)[..., None]], -1)
    J = np.zeros((F, P, NUM_JOINTS, 3))
    idx = JOINT_INDEX

    def put(name, value):
        J[:, :, idx[name]] = value

    s3 = lambda v: v[None, :, None]  # noqa: E731  per-person scalar [P] -> broadcast [1 x P x 1]
    for side, sgn, leg_phase in (("l", 1, phi), ("r", -1, phi + np.pi)):
        hip = pelvis + sgn * s3(seg["hip_half"]) * left
        alpha = a * 0.42 * np.sin(leg_phase)                          # thigh swing
        beta = 0.05 + a * 1.0 * np.maximum(0, np.cos(leg_phase)) ** 1.5  # knee flexes in swing
        knee = hip + s3(seg["thigh"]) * (np.sin(alpha)[..., None] * fwd - np.cos(alpha)[..., None] * z)
        ank = knee + s3(seg["shank"]) * (np.sin(alpha - beta)[..., None] * fwd
                                         - np.cos(alpha - beta)[..., None] * z)
        put(f"{side}_hip", hip)
        put(f"{side}_knee", knee)
        put(f"{side}_ankle", ank)
    lean = 0.06 * a
    neck = pelvis + s3(seg["torso"]) * (np.sin(lean)[..., None] * fwd + np.cos(lean)[..., None] * z)
    for k, (side, sgn) in enumerate((("l", 1), ("r", -1))):
        sh = neck + sgn * s3(seg["shoulder_half"]) * left
        e = motion.arm_elevation_rad[..., k]
        az = motion.arm_azimuth_rad[..., k]
        plane = np.cos(az)[..., None] * fwd + np.sin(az)[..., None] * sgn * left
        upper = np.sin(e)[..., None] * plane - np.cos(e)[..., None] * z
        e2 = e + motion.elbow_flex_rad[..., k]
        fore = np.sin(e2)[..., None] * plane - np.cos(e2)[..., None] * z
        elbow = sh + s3(seg["upper_arm"]) * upper
        put(f"{side}_shoulder", sh)
        put(f"{side}_elbow", elbow)
        put(f"{side}_wrist", elbow + s3(seg["forearm"]) * fore)
    hy = motion.head_yaw_rad
    hf = np.stack([np.cos(hy), np.sin(hy), np.zeros_like(hy)], -1)
    hl = np.stack([-np.sin(hy), np.cos(hy), np.zeros_like(hy)], -1)
    head = neck + s3(seg["head"]) * z + 0.01 * fwd
    put("nose", head + s3(seg["nose_forward"]) * hf - 0.01 * z)
    for side, sgn in (("l", 1), ("r", -1)):
        put(f"{side}_eye", head + s3(seg["eye_forward"]) * hf + 0.012 * z + sgn * s3(seg["eye_half"]) * hl)
        put(f"{side}_ear", head + sgn * s3(seg["ear_half"]) * hl - 0.01 * hf)
    return J


def body_capsules(joints: np.ndarray, statures_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Capsules of each body: ends A, B [... x P x S x 3] and radii [P x S] (metres)."""
    def point(names):
        return np.mean([joints[..., JOINT_INDEX[n], :] for n in names], axis=0)

    A = np.stack([point(c[0]) for c in _CAPSULES], axis=-2)
    B = np.stack([point(c[1]) for c in _CAPSULES], axis=-2)
    radii = CAPSULE_RADII_M[None, :] * (np.asarray(statures_m, float)[:, None] / 1.75)
    return A, B, radii
