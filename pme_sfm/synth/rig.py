"""Static cameras placed arbitrarily around the area, all looking at it (pure numpy, no I/O)."""
from __future__ import annotations

import numpy as np

from pme_sfm.geometry import camera_center
from pme_sfm.scene import Camera


def look_at(center_world: np.ndarray, target_world: np.ndarray, roll_rad: float = 0.0):
    """World->camera (R, t) of a camera at ``center_world`` looking at ``target_world``.

    OpenCV camera axes: x right, y down, z forward; world z is up.
    """
    fwd = target_world - center_world
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    right, down = c * right + s * down, -s * right + c * down
    R = np.stack([right, down, fwd])
    return R, -R @ center_world


def make_rig(num_cameras: int, area_size_m, rng: np.random.Generator, distance_m=(4.0, 8.0),
             height_m=(1.0, 3.5), yaw_span_deg: float = 360.0, yaw_jitter_deg: float = 25.0,
             look_at_jitter_m: float = 0.6,
             roll_deg: float = 2.0, image_sizes=((1920, 1080),), camera_models=("PINHOLE", "OPENCV"),
             fov_coverage: float = 1.0, focal_jitter: float = 0.15, max_k1: float = 0.06,
             names: list[str] | None = None) -> tuple[dict[str, Camera], dict[str, tuple]]:
    """Cameras spread around the area centre (yaw evenly spaced over ``yaw_span_deg`` + jitter,
    random distance,
    height, look-at point and roll). The focal length frames ``fov_coverage`` times the area's
    half diagonal at the camera's distance (jittered), so some cameras see the whole area and some
    only part of it. Returns (cameras, cam_from_world {name: (R [3 x 3], t [3])})."""
    names = names or [f"cam{i}" for i in range(num_cameras)]
    half_diag = 0.5 * float(np.hypot(*area_size_m))
    base_yaw = rng.uniform(0, 2 * np.pi)
    cameras, poses = {}, {}
    for i, name in enumerate(names):
        # evenly over the span (a full circle: no camera repeats another's place)
        step = np.radians(yaw_span_deg) / (num_cameras if yaw_span_deg >= 360 else max(num_cameras - 1, 1))
        yaw = base_yaw + step * i + np.radians(rng.uniform(-yaw_jitter_deg, yaw_jitter_deg))
        dist = rng.uniform(*distance_m)
        center = np.array([dist * np.cos(yaw), dist * np.sin(yaw), rng.uniform(*height_m)])
        target = np.array([*rng.uniform(-look_at_jitter_m, look_at_jitter_m, 2), rng.uniform(0.8, 1.2)])
        R, t = look_at(center, target, np.radians(rng.uniform(-roll_deg, roll_deg)))
        width, height = (int(v) for v in image_sizes[rng.integers(len(image_sizes))])
        # horizontally, the image spans ``fov_coverage`` x the area's half diagonal at the
        # look-at distance (jittered): < 1 = parts of the area are out of view
        view_dist = np.linalg.norm(target - center)
        f = 0.5 * width * view_dist / (fov_coverage * half_diag) * (1 + rng.uniform(-focal_jitter,
                                                                                  focal_jitter))
        f = float(np.clip(f, 0.35 * width, 3.0 * width))
        cx = (width - 1) / 2 + rng.uniform(-0.01, 0.01) * width
        cy = (height - 1) / 2 + rng.uniform(-0.01, 0.01) * height
        model = str(camera_models[rng.integers(len(camera_models))])
        if model == "PINHOLE":
            params = [f, f * (1 + rng.uniform(-0.002, 0.002)), cx, cy]
        elif model == "OPENCV":
            k1 = rng.uniform(-max_k1, max_k1)
            params = [f, f * (1 + rng.uniform(-0.002, 0.002)), cx, cy, k1, -0.3 * k1 * rng.random(),
                      rng.uniform(-5e-4, 5e-4), rng.uniform(-5e-4, 5e-4)]
        elif model == "SIMPLE_RADIAL":
            params = [f, cx, cy, rng.uniform(-max_k1, max_k1)]
        else:
            params = [f, f, cx, cy]
            model = "PINHOLE"
        cameras[name] = Camera(name=name, model=model, width=width, height=height,
                               params=np.array(params, float))
        poses[name] = (R, t)
    return cameras, poses


def scene_size_m(cam_from_world: dict[str, tuple]) -> float:
    """Largest distance between two camera centres (metres)."""
    c = np.array([camera_center(R, t) for R, t in cam_from_world.values()])
    return float(np.max(np.linalg.norm(c[:, None] - c[None], axis=-1))) if len(c) > 1 else 0.0
