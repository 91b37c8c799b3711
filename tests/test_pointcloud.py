"""Point cloud PLY, camera frustums and the preview picture."""
from __future__ import annotations

import numpy as np
import pytest

from pme_sfm.scene import Camera
from pme_sfm.synth.rig import look_at

o3d = pytest.importorskip("open3d")
cv2 = pytest.importorskip("cv2")


def _cameras():
    out = {}
    for i, yaw in enumerate(np.radians([0, 90, 180])):
        R, t = look_at(np.array([5 * np.cos(yaw), 5 * np.sin(yaw), 2.5]), np.array([0.0, 0.0, 0.8]))
        out[f"cam{i}"] = (Camera(f"cam{i}", "PINHOLE", 640, 360, [450, 450, 319.5, 179.5]), R, t)
    return out


def _scene_points(rng, n=2000):
    pts = np.c_[rng.uniform(-3, 3, (n, 2)), np.zeros(n)]
    cols = np.tile([90, 140, 200], (n, 1)) + rng.integers(-20, 20, (n, 3))
    return pts, cols


def test_point_cloud_colours_counts_and_outliers(tmp_path):
    from pme_sfm.export.palette import identity_rgb
    from pme_sfm.export.pointcloud import write_point_cloud

    rng = np.random.default_rng(0)
    pts, cols = _scene_points(rng)
    outliers = rng.uniform(40, 60, (10, 3))
    joints = {0: rng.normal([0, 0, 1], 0.3, (17, 3)), 5: rng.normal([1, 1, 1], 0.3, (17, 3))}
    joints[5][3] = np.nan   # missing joint: dropped
    out = write_point_cloud(tmp_path / "cloud.ply", np.vstack([pts, outliers]),
                            np.vstack([cols, np.full((10, 3), 255)]), joints)
    pcd = o3d.io.read_point_cloud(str(out))
    xyz, rgb = np.asarray(pcd.points), np.round(np.asarray(pcd.colors) * 255).astype(int)
    n_scene = len(xyz) - 33
    assert 0.9 * len(pts) <= n_scene <= len(pts)           # outliers gone, the floor kept
    assert np.abs(xyz[:n_scene]).max() < 10
    np.testing.assert_array_equal(rgb[n_scene:n_scene + 17], np.tile(identity_rgb(0), (17, 1)))
    np.testing.assert_array_equal(rgb[n_scene + 17:], np.tile(identity_rgb(5), (16, 1)))
    assert not np.array_equal(identity_rgb(0), identity_rgb(5))
    np.testing.assert_allclose(xyz[n_scene:n_scene + 17], joints[0], atol=1e-6)
    # scene colours kept
    assert np.abs(rgb[:n_scene].mean(axis=0) - [90, 140, 200]).max() < 5

    down = write_point_cloud(tmp_path / "down.ply", pts, cols, voxel_size=0.5, outlier_std=None)
    n_down = len(o3d.io.read_point_cloud(str(down)).points)
    assert n_down < len(pts) / 4 and n_down <= 12 * 12 + 30


def test_preview_png(tmp_path):
    from pme_sfm.export.palette import identity_bgr
    from pme_sfm.export.preview import render_preview

    rng = np.random.default_rng(1)
    pts, cols = _scene_points(rng, 5000)
    person = rng.normal([0, 0, 1], 0.25, (17, 3))
    out = render_preview(tmp_path / "preview.png", pts, cols, _cameras(), {2: person}, size=(800, 450))
    img = cv2.imread(str(out))
    assert img.shape == (450, 800, 3)
    # the floor points, white frustum lines and the person's colour are all in the picture
    floor_like = np.all(np.abs(img.astype(int) - [200, 140, 90]) < 60, axis=2)  # BGR of the points
    assert floor_like.mean() > 0.05
    assert (img.min(axis=2) > 200).sum() > 50
    pc = np.array(identity_bgr(2))
    assert np.all(np.abs(img.astype(int) - pc) < 20, axis=2).sum() > 30
    # empty input still gives a picture (just the background)
    empty = render_preview(tmp_path / "empty.png", np.zeros((0, 3)), None, {}, size=(320, 200))
    assert cv2.imread(str(empty)).shape == (200, 320, 3)


def test_reconstruction_views_split_scene_points_from_joints(tmp_path):
    """A model whose images hold SIFT rows first: scene points go to scene_points.ply in the image
    colour, joints in their person's colour, and a preview is written; joints only: preview only."""
    pycolmap = pytest.importorskip("pycolmap")
    from pme_sfm.export.palette import identity_rgb
    from pme_sfm.export.pointcloud import model_scene_points, write_reconstruction_views
    from pme_sfm.reconstruction.database import SceneRows
    from pme_sfm.reconstruction.scene_features import SceneFeatures

    cams = _cameras()
    rng = np.random.default_rng(0)
    rec = pycolmap.Reconstruction()
    n_sift, n_joint = 30, 5
    floor = np.c_[rng.uniform(-2, 2, (n_sift, 2)), np.zeros(n_sift)]
    joints = np.c_[rng.uniform(-0.3, 0.3, (n_joint, 2)), rng.uniform(0.2, 1.6, n_joint)]
    images, feats = {}, {}
    for i, (name, (cam, R, t)) in enumerate(cams.items(), start=1):
        rec.add_camera_with_trivial_rig(cam.to_pycolmap(camera_id=i))
        im = pycolmap.Image(name=name, camera_id=i, image_id=i)
        proj = (np.vstack([floor, joints]) @ R.T + t)
        uv = proj[:, :2] / proj[:, 2:] * 450 + [320, 180]   # COLMAP pixels
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(p) for p in uv])
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        images[name] = np.full((360, 640, 3), (10, 20, 200), np.uint8)   # BGR: red in RGB
        feats[name] = SceneFeatures(np.zeros((n_sift, 2)), np.tile([1.0, 0, 0, 1], (n_sift, 1)),
                                    np.zeros((n_sift, 128), np.uint8))
    for k, X in enumerate(np.vstack([floor, joints])):
        track = pycolmap.Track()
        for i in (1, 2):
            track.add_element(i, k)
        rec.add_point3D(X, track, np.zeros(3, np.uint8))
    rows = SceneRows(features=feats, matches={}, images=images)
    pts, cols = model_scene_points(rec, {n: n_sift for n in cams}, images)
    assert len(pts) == n_sift and np.allclose(np.sort(pts[:, 0]), np.sort(floor[:, 0]))
    assert (cols == [200, 20, 10]).all()

    skeletons = {0: {7: np.vstack([joints, np.full((12, 3), np.nan)])}}
    poses = {n: (R, t) for n, (_, R, t) in cams.items()}
    cameras = {n: c for n, (c, _, _) in cams.items()}
    written = write_reconstruction_views(tmp_path / "a", rec, skeletons, cameras, poses, rows, outlier_std=None)
    assert [p.name for p in written] == ["scene_points.ply", "preview.png"]
    cloud = o3d.io.read_point_cloud(str(tmp_path / "a" / "scene_points.ply"))
    c = np.round(np.asarray(cloud.colors) * 255).astype(int)
    assert len(c) == n_sift + n_joint
    assert (c[:n_sift] == [200, 20, 10]).all() and (c[n_sift:] == identity_rgb(7)).all()
    assert cv2.imread(str(tmp_path / "a" / "preview.png")).shape == (720, 1280, 3)
    written = write_reconstruction_views(tmp_path / "b", rec, skeletons, cameras, poses, None)
    assert [p.name for p in written] == ["preview.png"]
