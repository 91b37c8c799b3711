"""One PLY of the scene points and the people's joints, and camera frustums as a mesh (Open3D, trimesh).

Colours: scene points keep their own (RGB, e.g. from the COLMAP model); joints get one colour per
person id from ``pme_sfm.export.palette.identity_rgb`` (as in the overlays and the viewer). Outlier removal and
down-sampling apply to the scene points only: joints are few and each one matters.
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from pme_sfm.export.palette import as_rgb_uint8, identity_rgb
from pme_sfm.scene import Camera

logger = logging.getLogger(__name__)


def clean_points(points: np.ndarray, colors: np.ndarray, voxel_size: float | None = None,
                 outlier_std: float | None = 2.0, nb_neighbors: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Statistical outlier removal (points whose mean distance to ``nb_neighbors`` neighbours is above
    mean + outlier_std * std) then optional voxel down-sampling. Returns (points [K x 3], RGB uint8 [K x 3])."""
    import open3d as o3d

    pts = np.asarray(points, float).reshape(-1, 3)
    cols = as_rgb_uint8(colors, len(pts))
    keep = np.isfinite(pts).all(axis=1)
    pts, cols = pts[keep], cols[keep]
    if not len(pts):
        return pts, cols
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(cols / 255.0)
    if outlier_std is not None and len(pts) > nb_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=nb_neighbors, std_ratio=float(outlier_std))
    if voxel_size:
        pcd = pcd.voxel_down_sample(float(voxel_size))
    return (np.asarray(pcd.points), np.clip(np.round(np.asarray(pcd.colors) * 255), 0, 255).astype(np.uint8))


def write_point_cloud(out_ply: str | Path, scene_points: np.ndarray, scene_colors=None,
                      joints_by_person: dict[int, np.ndarray] | None = None,
                      voxel_size: float | None = None, outlier_std: float | None = 2.0) -> Path:
    """Write one binary PLY: cleaned scene points [N x 3] with their colours (RGB, uint8 or 0..1
    floats) followed by the joints {person id: [M x 3]} (NaN rows dropped) in the person's colour.
    Returns the path."""
    import open3d as o3d

    pts, cols = clean_points(np.asarray(scene_points, float).reshape(-1, 3),
                             None if scene_colors is None else np.asarray(scene_colors).reshape(-1, 3),
                             voxel_size, outlier_std)
    n_scene = len(pts)
    parts, colparts = [pts], [cols]
    for pid, joints in sorted((joints_by_person or {}).items()):
        j = np.asarray(joints, float).reshape(-1, 3)
        j = j[np.isfinite(j).all(axis=1)]
        parts.append(j)
        colparts.append(np.tile(identity_rgb(int(pid)), (len(j), 1)))
    all_pts, all_cols = np.vstack(parts), np.vstack(colparts)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(all_pts))
    pcd.colors = o3d.utility.Vector3dVector(all_cols / 255.0)
    out_ply = Path(out_ply)
    out_ply.parent.mkdir(parents=True, exist_ok=True)
    # open3d writes by file name: write a hidden sibling, then rename (the PLY appears complete)
    tmp = out_ply.with_name(f".tmp-{os.getpid()}-{out_ply.name}")
    try:
        if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=False):
            raise OSError(f"{out_ply}: open3d could not write the point cloud")
        os.replace(tmp, out_ply)
    finally:
        tmp.unlink(missing_ok=True)
    logger.info("point cloud %s: %d scene points, %d joints", out_ply, n_scene, len(all_pts) - n_scene)
    return out_ply


# ----------------------------------------------------------------------------- reconstruction outputs

def model_scene_points(model, offsets: dict[str, int], images: dict[str, np.ndarray] | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The background (SIFT) points of a pycolmap Reconstruction whose images hold SIFT rows first.

    offsets: {image name: first joint row}; a point is a scene point when its first track element
    is a SIFT row. Colours (RGB uint8) come from ``images`` {name: BGR image} at that observation
    (the model's own colours otherwise). Returns (points [N x 3], colours [N x 3]).
    """
    pts, cols = [], []
    for p in model.points3D.values():
        el = p.track.elements[0]
        image = model.image(el.image_id)
        if el.point2D_idx >= offsets.get(image.name, 0):
            continue
        pts.append(p.xyz)
        img = (images or {}).get(image.name)
        if img is None:
            cols.append(np.asarray(p.color, np.uint8))
            continue
        x, y = image.points2D[el.point2D_idx].xy - 0.5   # COLMAP -> OpenCV pixels
        xi, yi = int(np.clip(round(x), 0, img.shape[1] - 1)), int(np.clip(round(y), 0, img.shape[0] - 1))
        cols.append(img[yi, xi, ::-1].astype(np.uint8))
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
    return np.asarray(pts, float), np.asarray(cols, np.uint8)


def joints_by_person(skeletons: dict[int, dict[int, np.ndarray]]) -> dict[int, np.ndarray]:
    """{frame: {person id: [17 x 3]}} -> {person id: [K x 3]} all finite joints of that person."""
    out: dict[int, list] = {}
    for people in skeletons.values():
        for pid, j in people.items():
            j = np.asarray(j, float).reshape(-1, 3)
            out.setdefault(int(pid), []).append(j[np.isfinite(j).all(axis=1)])
    return {p: np.vstack(v) for p, v in out.items()}


def sample_skeletons(skeletons: dict[int, dict[int, np.ndarray]], num_frames: int = 4) -> dict[int, np.ndarray]:
    """{person id: [F x 17 x 3]} of ``num_frames`` evenly spaced frames (NaN where a person is absent)."""
    frames = sorted(skeletons)
    if not frames:
        return {}
    pick = [frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, num_frames).round().astype(int))]
    ids = sorted({p for f in pick for p in skeletons[f]})
    out = {}
    for pid in ids:
        stack = [np.asarray(skeletons[f].get(pid, np.full((17, 3), np.nan)), float) for f in pick]
        out[pid] = np.stack(stack)
    return out


PREVIEW_MAX_POINTS = 200_000  # points drawn in preview.png (its renderer needs ~1 kB per point)


def write_reconstruction_views(out_dir: str | Path, model, skeletons: dict[int, dict[int, np.ndarray]],
                               cameras: dict[str, Camera], cam_from_world: dict[str, tuple[np.ndarray, np.ndarray]],
                               scene_rows=None, frustum_size_m: float | None = None,
                               voxel_size: float | None = None, outlier_std: float | None = 2.0) -> list[Path]:
    """OUT/scene_points.ply (only with background SIFT: scene points + joints by person) and
    OUT/preview.png (always: scene points or joints, cameras, a few frames of skeletons).

    scene_rows: ``pme_sfm.reconstruction.database.SceneRows`` or None. Returns the paths written.
    """
    from pme_sfm.export.preview import render_preview

    out_dir = Path(out_dir)
    written = []
    joints = joints_by_person(skeletons)
    cams = {n: (cameras[n], *cam_from_world[n]) for n in cameras if n in cam_from_world}
    if scene_rows is not None:
        from pme_sfm.reconstruction.database import joint_row_offsets

        pts, cols = model_scene_points(model, joint_row_offsets(cameras, scene_rows), scene_rows.images)
        written.append(write_point_cloud(out_dir / "scene_points.ply", pts, cols, joints,
                                         voxel_size=voxel_size, outlier_std=outlier_std))
        pts, cols = clean_points(pts, cols, voxel_size, outlier_std)
    else:
        pts = np.vstack([j for j in joints.values()]) if joints else np.zeros((0, 3))
        cols = np.vstack([np.tile(identity_rgb(p), (len(j), 1)) for p, j in joints.items()]) if joints \
            else np.zeros((0, 3), np.uint8)
    if len(pts) > PREVIEW_MAX_POINTS:  # a long recording's millions of joints: a spread sample draws the same cloud
        pick = np.linspace(0, len(pts) - 1, PREVIEW_MAX_POINTS).round().astype(int)
        pts, cols = pts[pick], cols[pick]
    written.append(render_preview(out_dir / "preview.png", pts, cols, cams, sample_skeletons(skeletons),
                                  frustum_size_m=frustum_size_m))
    return written
