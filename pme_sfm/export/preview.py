"""A picture of the reconstruction: points, cameras and people, rendered offscreen to PNG (numpy + OpenCV).

A software renderer (no display, no GPU): a virtual pinhole camera looks at the scene from above
and behind the cameras, points are splatted with a z-buffer and dimmed with distance, a floor
grid is drawn perpendicular to the cameras' mean "up", camera frustums are drawn as lines with
their names, joints as dots in their person's colour with bones between them.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from pme_sfm.scene import Camera

logger = logging.getLogger(__name__)

BACKGROUND_TOP = np.array([62, 52, 44], float)     # BGR gradient, dark blue-grey
BACKGROUND_BOTTOM = np.array([24, 20, 18], float)
FRUSTUM_BGR = (235, 235, 235)


def _normalize(v: np.ndarray) -> np.ndarray:
    """v / |v| (v itself when it is nearly zero)."""
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def view_camera(points: np.ndarray, centers: np.ndarray, forwards: np.ndarray, ups: np.ndarray,
                size: tuple[int, int], hfov_deg: float = 60.0, elevation_deg: float = 35.0):
    """World->view (R, t) and intrinsics K of a virtual camera above and behind the cameras.

    points [N x 3] (what should be in view), centers / forwards / ups [C x 3] of the real cameras.
    Returns (R [3 x 3], t [3], K [3 x 3], up [3]).
    """
    allpts = np.vstack([p for p in (points, centers) if len(p)]) if (len(points) or len(centers)) \
        else np.zeros((1, 3))
    up = _normalize(ups.mean(axis=0)) if len(ups) else np.array([0.0, 0.0, 1.0])
    if np.linalg.norm(up) < 0.5:
        up = np.array([0.0, 0.0, 1.0])
    target = np.median(points, axis=0) if len(points) else allpts.mean(axis=0)
    radius = float(np.percentile(np.linalg.norm(allpts - target, axis=1), 95)) if len(allpts) > 1 else 1.0
    radius = max(radius, 1e-3)
    # look the way the cameras look on average (from behind them); if they surround the scene,
    # their mean direction vanishes: look along the first camera instead
    fwd = forwards.mean(axis=0) if len(forwards) else np.array([1.0, 0.0, 0.0])
    if np.linalg.norm(fwd - (fwd @ up) * up) < 0.3 and len(forwards):
        fwd = forwards[0]
    fwd = fwd - (fwd @ up) * up
    if np.linalg.norm(fwd) < 1e-6:
        fwd = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    fwd = _normalize(fwd)
    w, h = size
    f = 0.5 * w / np.tan(np.radians(hfov_deg) / 2)
    vfov = 2 * np.arctan(0.5 * h / f)
    dist = 1.15 * radius / np.sin(min(np.radians(hfov_deg), vfov) / 2)
    el = np.radians(elevation_deg)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    for _ in range(12):  # back off until every camera is in the picture (with a margin)
        eye = target - fwd * dist * np.cos(el) + up * dist * np.sin(el)
        z = _normalize(target - eye)
        x = _normalize(np.cross(z, up))     # right
        y = np.cross(z, x)                  # down
        R = np.stack([x, y, z])
        if not len(centers):
            break
        uv, depth = _project(centers, R, -R @ eye, K)
        inside = (depth > 0) & (uv[:, 0] > 0.05 * w) & (uv[:, 0] < 0.95 * w) & \
                 (uv[:, 1] > 0.05 * h) & (uv[:, 1] < 0.92 * h)
        if inside.all():
            break
        dist *= 1.2
    return R, -R @ eye, K, up


def _project(points: np.ndarray, R, t, K) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [N x 2] and depths [N] of world points [N x 3] in the pinhole view (R, t, K)."""
    cam = points @ R.T + t
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + K[:2, 2]
    return uv, z


def _line(img, p, q, color, thickness=1):
    """An anti-aliased line from p to q, skipped when an end is not finite or absurdly far out."""
    import cv2

    if np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and np.abs(np.r_[p, q]).max() < 1e5:
        cv2.line(img, (int(round(p[0])), int(round(p[1]))), (int(round(q[0])), int(round(q[1]))),
                 color, thickness, cv2.LINE_AA)


def _splat(img: np.ndarray, uv: np.ndarray, z: np.ndarray, colors_bgr: np.ndarray, radius: int) -> None:
    """Draw points as (2r+1)^2 squares, nearest point wins each pixel."""
    h, w = img.shape[:2]
    offs = np.arange(-radius, radius + 1)
    du, dv = np.meshgrid(offs, offs)
    u = (np.round(uv[:, 0])[:, None] + du.ravel()).astype(np.int64)
    v = (np.round(uv[:, 1])[:, None] + dv.ravel()).astype(np.int64)
    zz = np.repeat(z[:, None], du.size, axis=1)
    idx = np.repeat(np.arange(len(z))[:, None], du.size, axis=1)
    ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    pix = (v * w + u)[ok]
    zz, idx = zz[ok], idx[ok]
    order = np.lexsort((zz, pix))          # by pixel, then nearest first
    pix, idx = pix[order], idx[order]
    first = np.r_[True, pix[1:] != pix[:-1]]
    flat = img.reshape(-1, 3)
    flat[pix[first]] = colors_bgr[idx[first]]


def render_preview(out_png: str | Path, points: np.ndarray, colors=None,
                   cameras: dict[str, tuple[Camera, np.ndarray, np.ndarray]] | None = None,
                   skeletons: dict[int, np.ndarray] | None = None, size: tuple[int, int] = (1280, 720),
                   frustum_size_m: float | None = None, point_radius_px: int = 1) -> Path:
    """Render points [N x 3] (RGB colours [N x 3], uint8 or 0..1), cameras {name: (Camera, R, t)}
    (world->camera) and skeletons {person id: [J x 3] or [F x J x 3] COCO-17 joints, NaN = missing}
    to a PNG of ``size`` (width, height). Returns the path."""
    from pme_sfm.export.palette import as_rgb_uint8

    w, h = int(size[0]), int(size[1])
    pts = np.asarray(points, float).reshape(-1, 3)
    cols = as_rgb_uint8(colors, len(pts))[:, ::-1]
    keep = np.isfinite(pts).all(axis=1)
    pts, cols = pts[keep], cols[keep]
    cameras = cameras or {}
    skel = {int(k): np.asarray(v, float).reshape(-1, np.asarray(v).shape[-2], 3)
            for k, v in (skeletons or {}).items()}
    joints_all = np.vstack([s.reshape(-1, 3) for s in skel.values()]) if skel else np.zeros((0, 3))
    joints_all = joints_all[np.isfinite(joints_all).all(axis=1)]

    centers, forwards, ups = _camera_axes(cameras)
    focus = np.vstack([pts, joints_all]) if len(joints_all) else pts
    if not len(focus):
        focus = centers
    view = view_camera(focus, centers, forwards, ups, (w, h))

    img = _background(w, h)
    ref = np.vstack([p for p in (pts, joints_all) if len(p)]) if (len(pts) or len(joints_all)) else centers
    if len(ref):
        _draw_floor_grid(img, ref, view)
    if len(pts):
        _draw_points(img, pts, cols, view, point_radius_px)
    if len(centers):
        extent = np.ptp(np.vstack([centers, focus]), axis=0).max() if len(focus) else 1.0
        _draw_cameras(img, cameras, frustum_size_m or 0.06 * max(extent, 1e-3), view)
    _draw_people(img, skel, view)
    return _write_png(out_png, img)


def _camera_axes(cameras: dict[str, tuple[Camera, np.ndarray, np.ndarray]]):
    """The cameras' centres, viewing directions and "up" directions (-y), each [C x 3] in the world frame."""
    centers = np.array([-np.asarray(R).T @ np.asarray(t) for _, R, t in cameras.values()]).reshape(-1, 3)
    forwards = np.array([np.asarray(R)[2] for _, R, _ in cameras.values()]).reshape(-1, 3)
    ups = np.array([-np.asarray(R)[1] for _, R, _ in cameras.values()]).reshape(-1, 3)
    return centers, forwards, ups


def _background(w: int, h: int) -> np.ndarray:
    """A w x h BGR image with the vertical background gradient."""
    ramp = np.linspace(0, 1, h)[:, None, None]
    return (BACKGROUND_TOP * (1 - ramp) + BACKGROUND_BOTTOM * ramp).repeat(w, axis=1).astype(np.uint8)


def _draw_floor_grid(img: np.ndarray, ref: np.ndarray, view) -> None:
    """A grid perpendicular to "up" at the low end of ``ref`` [N x 3] (the points or the joints' feet)."""
    Rv, tv, Kv, up = view
    heights = ref @ up
    floor_h = float(np.percentile(heights, 2))
    center = np.median(ref, axis=0)
    center = center + (floor_h - center @ up) * up
    span = float(np.percentile(np.linalg.norm(ref - np.median(ref, axis=0), axis=1), 90)) * 1.5 + 1e-3
    step = 10 ** np.floor(np.log10(span / 4))
    e1 = _normalize(np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0]))
    e2 = np.cross(up, e1)
    n_lines = int(np.ceil(span / step))
    for k in range(-n_lines, n_lines + 1):
        for a, b in ((e1, e2), (e2, e1)):
            seg = center + a * k * step + b * np.array([[-1.0], [1.0]]) * n_lines * step
            # clip the segment to the part in front of the view camera
            uvs, zs = _project(seg, Rv, tv, Kv)
            if (zs > 1e-3).all():
                _line(img, uvs[0], uvs[1], (80, 72, 66) if k else (110, 100, 92), 1)


def _draw_points(img: np.ndarray, pts: np.ndarray, cols_bgr: np.ndarray, view, radius_px: int) -> None:
    """The points [N x 3] in their BGR colours, z-buffered and dimmer with distance."""
    Rv, tv, Kv, _ = view
    uv, z = _project(pts, Rv, tv, Kv)
    front = z > 1e-6
    uv, z, c = uv[front], z[front], cols_bgr[front].astype(float)
    if len(z):
        near, far = np.percentile(z, 2), np.percentile(z, 98) + 1e-9
        shade = 1.0 - 0.45 * np.clip((z - near) / (far - near), 0, 1)
        _splat(img, uv, z, (c * shade[:, None]).astype(np.uint8), radius_px)


def _draw_cameras(img: np.ndarray, cameras: dict[str, tuple[Camera, np.ndarray, np.ndarray]],
                  frustum_size_m: float, view) -> None:
    """Each camera's frustum (its top edge in red: shows "up") and its name."""
    import cv2

    from pme_sfm.geometry import frustum_vertices

    Rv, tv, Kv, _ = view
    h, w = img.shape[:2]
    for name, (cam, R, t) in cameras.items():
        corners = frustum_vertices(cam, R, t, frustum_size_m)
        uv, z = _project(corners, Rv, tv, Kv)
        if (z <= 1e-6).any():
            continue
        for i in range(1, 5):
            _line(img, uv[0], uv[i], FRUSTUM_BGR, 1)
            _line(img, uv[i], uv[1 + i % 4], FRUSTUM_BGR, 1)
        _line(img, uv[1], uv[2], (60, 60, 230), 2)  # top edge in red: shows "up"
        x, y = uv[0] + [6, -6]
        if 0 <= x < w and 0 <= y < h:
            cv2.putText(img, str(name), (int(x), int(y)), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (255, 255, 255), 1, cv2.LINE_AA)


def _draw_people(img: np.ndarray, skeletons: dict[int, np.ndarray], view) -> None:
    """Joints as dots and bones as lines in each person's colour; {id: [F x J x 3]}, thinner for many frames."""
    import cv2

    from pme_sfm.export.palette import identity_bgr
    from pme_sfm.skeleton import COCO17_BONES

    Rv, tv, Kv, _ = view
    for pid, frames in sorted(skeletons.items()):
        bgr = identity_bgr(pid)
        thick = 2 if len(frames) <= 3 else 1
        for joints in frames:
            uv, z = _project(joints, Rv, tv, Kv)
            ok = np.isfinite(uv).all(axis=1) & (z > 1e-6)
            for a, b in COCO17_BONES:
                if a < len(joints) and b < len(joints) and ok[a] and ok[b]:
                    _line(img, uv[a], uv[b], bgr, thick)
            for p in uv[ok]:
                cv2.circle(img, (int(round(p[0])), int(round(p[1]))), 3 if thick == 2 else 2, bgr, -1,
                           cv2.LINE_AA)


def _write_png(out_png: str | Path, img: np.ndarray) -> Path:
    """Encode ``img`` as PNG and write it atomically."""
    import cv2

    from pme_sfm.atomic import atomic_file

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{out_png}: PNG encoding failed")
    with atomic_file(out_png, "wb") as f:
        f.write(buf.tobytes())
    return Path(out_png)
