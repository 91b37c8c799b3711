"""Images of a textured static background (floor and walls) for synthetic cameras (numpy + cv2, no I/O).

The background is a set of finite planar rectangles (``Plane``) carrying a procedural texture
(noise plus many random shapes: corners and blobs at many scales, so SIFT finds plenty of distinct
features), deterministic per seed. Images are made by casting one ray per pixel through the
camera model (distortion included) and sampling the texture of the nearest plane hit, with a
small mip-map pyramid against aliasing so that distant surfaces look alike from every camera.

World frame as in ``pme_sfm.synth``: metres, z up, floor at z = 0. Poses are world->camera
(``x_cam = R @ X + t``). Pixels follow OpenCV's convention (top-left pixel centre at (0, 0)).
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numpy as np

from pme_sfm.scene import Camera

logger = logging.getLogger(__name__)

# Rays that hit nothing (above the walls) get this flat, featureless grey (BGR).
SKY_BGR = (200, 190, 180)


@dataclass(frozen=True)
class Plane:
    """A textured rectangle: points ``origin + a * u_axis + b * v_axis`` with a in [0, size_m[0]],
    b in [0, size_m[1]]; u_axis and v_axis are orthonormal (metres, world frame)."""

    name: str
    origin: tuple[float, float, float]
    u_axis: tuple[float, float, float]
    v_axis: tuple[float, float, float]
    size_m: tuple[float, float]
    brightness: float = 1.0   # constant shading so floor and walls differ in tone

    @property
    def normal(self) -> np.ndarray:
        return np.cross(np.asarray(self.u_axis, float), np.asarray(self.v_axis, float))


def default_planes(half_size_m: float = 10.0, wall_height_m: float = 5.0) -> list[Plane]:
    """Floor z = 0 over [-half, half]^2 and four walls at x = ±half, y = ±half, height 0..wall_height_m."""
    h, H = float(half_size_m), float(wall_height_m)
    side = 2 * h
    return [
        Plane("floor", (-h, -h, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (side, side), 1.0),
        Plane("wall_x-", (-h, -h, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (side, H), 0.85),
        Plane("wall_x+", (h, -h, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (side, H), 0.8),
        Plane("wall_y-", (-h, -h, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (side, H), 0.9),
        Plane("wall_y+", (-h, h, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (side, H), 0.75),
    ]


def distance_to_planes(points_world: np.ndarray, planes: list[Plane] | None = None) -> np.ndarray:
    """Distance [N] of points [N x 3] (world, metres) to the nearest of the finite rectangles."""
    planes = default_planes() if planes is None else planes
    pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
    best = np.full(len(pts), np.inf)
    for pl in planes:
        rel = pts - np.asarray(pl.origin, float)
        u, v = np.asarray(pl.u_axis, float), np.asarray(pl.v_axis, float)
        a = np.clip(rel @ u, 0.0, pl.size_m[0])
        b = np.clip(rel @ v, 0.0, pl.size_m[1])
        closest = np.asarray(pl.origin, float) + a[:, None] * u + b[:, None] * v
        best = np.minimum(best, np.linalg.norm(pts - closest, axis=1))
    return best


# ----------------------------------------------------------------------------- texture

@functools.lru_cache(maxsize=16)
def _texture_pyramid(seed: int, index: int, size_m: tuple[float, float], texel_m: float,
                     levels: int) -> tuple[np.ndarray, ...]:
    """Procedural BGR texture of one plane (deterministic per seed and plane index) and its mip levels."""
    import cv2

    rng = np.random.default_rng([int(seed), int(index)])
    w = max(16, int(round(size_m[0] / texel_m)))
    h = max(16, int(round(size_m[1] / texel_m)))
    # value noise at a few octaves: smooth gradients everywhere, no large flat areas
    img = np.zeros((h, w, 3), np.float32)
    for cell_px, amp in ((256, 0.35), (64, 0.25), (16, 0.2)):
        small = rng.random((max(2, h // cell_px + 2), max(2, w // cell_px + 2), 3)).astype(np.float32)
        img += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = np.clip(img * 255.0 / 0.8, 0, 255).astype(np.uint8)
    # many shapes of random size and colour: corners and blobs at many scales
    area_m2 = size_m[0] * size_m[1]
    num_shapes = int(min(60000, 60 * area_m2))
    sizes = np.exp(rng.uniform(np.log(0.02), np.log(0.4), num_shapes)) / texel_m
    centers = rng.random((num_shapes, 2)) * [w, h]
    colors = rng.integers(0, 256, (num_shapes, 3))
    kinds = rng.integers(0, 3, num_shapes)
    for c, s, col, kind in zip(centers, sizes, colors, kinds):
        col = tuple(int(x) for x in col)
        cx, cy, r = int(c[0]), int(c[1]), max(1, int(s / 2))
        if kind == 0:
            cv2.circle(img, (cx, cy), r, col, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (cx - r, cy - int(r * 0.6)), (cx + r, cy + int(r * 0.6)), col, -1)
        else:
            pts = (c + rng.uniform(-r, r, (3, 2))).astype(np.int32)
            cv2.fillPoly(img, [pts], col, cv2.LINE_AA)
    pyramid = [img]
    for _ in range(levels - 1):
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    return tuple(pyramid)


# ----------------------------------------------------------------------------- rendering

def _pixel_rays(camera: Camera, scale: float) -> tuple[np.ndarray, int, int]:
    """Unit-z camera-frame ray directions [H' x W' x 3] for an image scaled by ``scale``."""
    w, h = int(round(camera.width * scale)), int(round(camera.height * scale))
    # centre of output pixel (i, j) in original OpenCV pixels
    xs = (np.arange(w, dtype=np.float64) + 0.5) / scale - 0.5
    ys = (np.arange(h, dtype=np.float64) + 0.5) / scale - 0.5
    if camera.model in ("PINHOLE", "SIMPLE_PINHOLE") or not np.any(camera.dist_coeffs):
        K = camera.K
        nx = (xs - K[0, 2]) / K[0, 0]
        ny = (ys - K[1, 2]) / K[1, 1]
        rays = np.empty((h, w, 3))
        rays[..., 0] = nx[None, :]
        rays[..., 1] = ny[:, None]
    else:
        grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        rays = np.empty((h * w, 3))
        rays[:, :2] = camera.undistort_to_normalized(grid)
        rays = rays.reshape(h, w, 3)
    rays[..., 2] = 1.0
    return rays, w, h


def _sample(tex: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at texel coordinates u, v [N] -> [N x 3] (cv2 maps are < 32767 wide)."""
    import cv2

    n = len(u)
    cols = 1024
    rows = -(-n // cols)
    mu = np.zeros(rows * cols, np.float32)
    mv = np.zeros(rows * cols, np.float32)
    mu[:n], mv[:n] = u, v
    out = cv2.remap(tex, mu.reshape(rows, cols), mv.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REFLECT)
    return out.reshape(-1, 3)[:n]


@functools.lru_cache(maxsize=8)
def _pixel_rays_cached(model, width, height, params, scale):
    """``_pixel_rays`` in float32, cached per camera model, size, parameters and scale."""
    rays, w, h = _pixel_rays(Camera("_", model, width, height, np.array(params)), scale)
    return rays.astype(np.float32), w, h


def render_background(camera: Camera, R: np.ndarray, t: np.ndarray, planes: list[Plane] | None = None,
                      seed: int = 0, scale: float = 1.0, texel_m: float = 0.008,
                      return_depth: bool = False):
    """Render the textured planes as camera ``camera`` with world->camera pose (R [3 x 3], t [3]) sees them.

    scale: output size is round(width * scale) x round(height * scale) (the same view, fewer pixels).
    texel_m: texture resolution on the surfaces (metres per texel).
    Returns the BGR uint8 image [H' x W' x 3]; with ``return_depth`` also the z-depth [H' x W']
    in metres (inf where no plane is hit).
    """
    planes = default_planes() if planes is None else planes
    if scale <= 0:
        raise ValueError(f"{scale=} but expected > 0.")
    R = np.asarray(R, float).reshape(3, 3)
    t = np.asarray(t, float).reshape(3)
    rays_cam, w, h = _pixel_rays_cached(camera.model, int(camera.width), int(camera.height),
                                        tuple(float(p) for p in camera.params), float(scale))
    center = -R.T @ t
    # world directions with unit camera z, so the ray parameter s equals the z-depth
    dirs = rays_cam.reshape(-1, 3) @ R.astype(np.float32)
    depth, hit_plane, hit_ab = _nearest_hits(planes, center, dirs)
    out = np.empty((len(dirs), 3), np.uint8)
    out[:] = SKY_BGR
    # texels per output pixel along the ray's footprint: picks the mip level
    focal_px = 0.5 * (camera.K[0, 0] + camera.K[1, 1]) * scale
    for k, pl in enumerate(planes):
        idx = np.flatnonzero(hit_plane == k)
        if len(idx):
            out[idx] = _shade_plane(pl, k, dirs[idx], depth[idx], hit_ab[idx], focal_px, seed, texel_m)
    image = out.reshape(h, w, 3)
    if return_depth:
        return image, depth.reshape(h, w)
    return image


def _nearest_hits(planes: list[Plane], center: np.ndarray, dirs: np.ndarray):
    """Ray casting from ``center`` along ``dirs`` [N x 3] (float32, unit camera z): for each ray the z-depth
    of the nearest rectangle hit [N] (inf: none), its index [N] (-1: none) and the hit's (a, b) on it [N x 2]."""
    depth = np.full(len(dirs), np.inf, np.float32)
    hit_plane = np.full(len(dirs), -1, np.int8)
    hit_ab = np.zeros((len(dirs), 2), np.float32)
    for k, pl in enumerate(planes):
        o, u, v, n = (np.asarray(pl.origin, float), np.asarray(pl.u_axis, float),
                      np.asarray(pl.v_axis, float), pl.normal)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.float32((o - center) @ n) / (dirs @ n.astype(np.float32))
        ok = np.isfinite(s) & (s > 1e-6) & (s < depth)
        idx = np.flatnonzero(ok)
        if not len(idx):
            continue
        d = dirs[idx]
        a = np.float32((center - o) @ u) + s[idx] * (d @ u.astype(np.float32))
        b = np.float32((center - o) @ v) + s[idx] * (d @ v.astype(np.float32))
        inside = (a >= 0) & (a <= pl.size_m[0]) & (b >= 0) & (b <= pl.size_m[1])
        idx = idx[inside]
        depth[idx] = s[idx]
        hit_plane[idx] = k
        hit_ab[idx, 0] = a[inside]
        hit_ab[idx, 1] = b[inside]
    return depth, hit_plane, hit_ab


def _shade_plane(pl: Plane, index: int, d: np.ndarray, depth: np.ndarray, ab: np.ndarray, focal_px: float,
                 seed: int, texel_m: float, levels: int = 5) -> np.ndarray:
    """BGR uint8 colours [N x 3] of the rays ``d`` [N x 3] that hit plane ``pl`` at depth [N] and (a, b) [N x 2]:
    its texture sampled at the mip level of each pixel's footprint, times the plane's brightness."""
    pyramid = _texture_pyramid(int(seed), index, tuple(float(v) for v in pl.size_m), float(texel_m), levels)
    ray_len = np.sqrt(np.einsum("ij,ij->i", d, d))
    cos = np.abs(d @ pl.normal.astype(np.float32)) / ray_len
    footprint = depth * ray_len / focal_px / texel_m
    # oblique views stretch the footprint along one axis; use the geometric mean
    footprint = footprint / np.sqrt(np.maximum(cos, 0.05))
    level = np.clip(np.floor(np.log2(np.maximum(footprint, 1e-6))), 0, levels - 1).astype(int)
    col = np.empty((len(d), 3), np.float32)
    for lv in np.unique(level):
        sel = level == lv
        tex = pyramid[lv]
        f = 1.0 / (2 ** lv)
        # texel i of level 0 is centred at i * texel_m; cv2.pyrDown keeps level-0 texel 2i at i
        u = ab[sel, 0] / texel_m * f
        v = ab[sel, 1] / texel_m * f
        col[sel] = _sample(tex, u, v)
    return np.clip(col * pl.brightness, 0, 255).astype(np.uint8)
