"""`pme-sfm merge`: a scene model in its own frame is brought into the human model's frame."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from pme_sfm.geometry import Similarity
from pme_sfm.errors import InputError
from pme_sfm.scene import Camera
from pme_sfm.synth.rig import look_at

pycolmap = pytest.importorskip("pycolmap")


def _rotation(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def make_model(path, cams, poses, points, names, image_ids, color):
    """A COLMAP model: the given cameras/poses, the points observed by every camera that sees them."""
    rec = pycolmap.Reconstruction()
    for (name, cam), image_id in zip(cams.items(), image_ids):
        rec.add_camera_with_trivial_rig(cam.to_pycolmap(camera_id=image_id))
    obs = {}
    for (name, cam), image_id in zip(cams.items(), image_ids):
        R, t = poses[name]
        xc = points @ R.T + t
        uv = cam.project(xc) + 0.5   # COLMAP pixels
        ok = (xc[:, 2] > 0) & (uv[:, 0] > 0) & (uv[:, 0] < cam.width) & (uv[:, 1] > 0) & (uv[:, 1] < cam.height)
        img = pycolmap.Image(name=names[name], camera_id=image_id, image_id=image_id)
        img.points2D = [pycolmap.Point2D(p) for p in uv[ok]]
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
        obs[image_id] = np.flatnonzero(ok)
    for k, X in enumerate(points):
        track = pycolmap.Track()
        for image_id, idx in obs.items():
            pos = np.searchsorted(idx, k)
            if pos < len(idx) and idx[pos] == k:
                track.add_element(image_id, int(pos))
        if track.length() >= 2:
            rec.add_point3D(X, track, np.array(color, np.uint8))
    path.mkdir(parents=True, exist_ok=True)
    rec.write(str(path))
    return rec


@pytest.fixture
def models(tmp_path):
    """Human model in metres; scene model = the same cameras in a frame with a known similarity."""
    rng = np.random.default_rng(0)
    cams, poses = {}, {}
    for i, yaw in enumerate(np.radians([0, 80, 170, 260])):
        center = np.array([5 * np.cos(yaw), 5 * np.sin(yaw), 2.0 + 0.3 * i])
        name = f"cam{i}"
        poses[name] = look_at(center, np.array([0.0, 0.0, 1.0]))
        cams[name] = Camera(name, "PINHOLE", 640, 480, [500, 500, 319.5, 239.5])
    joints = rng.uniform([-1, -1, 0], [1, 1, 1.8], (60, 3))
    floor = np.c_[rng.uniform(-3, 3, (300, 2)), np.zeros(300)]
    # human_from_scene: what merge must recover
    truth = Similarity(2.5, _rotation([0.3, -0.5, 0.8], 70), np.array([1.0, -2.0, 0.5]))
    inv = truth.inverse()
    scene_poses = {n: inv.apply_to_camera(*p) for n, p in poses.items()}
    human = make_model(tmp_path / "human", cams, poses, joints, {n: n for n in cams}, [1, 2, 3, 4], (255, 0, 0))
    # the scene model names its images with an extension and numbers them differently
    scene = make_model(tmp_path / "scene", cams, scene_poses, inv.apply(floor),
                       {n: f"{n}.png" for n in cams}, [7, 5, 9, 6], (0, 200, 0))
    return tmp_path, truth, floor, human, scene, cams, poses


def test_merge_recovers_the_similarity(models):
    from pme_sfm.export.merge_models import main

    tmp, truth, floor, human, scene, _, poses = models
    out = main(tmp / "human", tmp / "scene", tmp / "out")
    info = json.loads((out / "merge.json").read_text())
    assert info["method"] == "sim3d_robust"
    assert info["shared_images"] == ["cam0", "cam1", "cam2", "cam3"]
    assert info["human_from_scene"]["scale"] == pytest.approx(truth.scale, rel=1e-6)
    np.testing.assert_allclose(info["human_from_scene"]["R"], truth.R, atol=1e-6)
    np.testing.assert_allclose(info["human_from_scene"]["t"], truth.t, atol=1e-6)

    merged = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert merged.num_images() == 4 and merged.num_points3D() == human.num_points3D() + scene.num_points3D()
    # human ids and poses kept; scene points land on the true floor; all tracks reproject exactly
    for image_id, img in human.images.items():
        m = merged.image(image_id)
        assert m.name == img.name
        np.testing.assert_allclose(m.cam_from_world().translation, img.cam_from_world().translation)
        assert m.num_points2D() == img.num_points2D() + scene.image(
            {"cam0": 7, "cam1": 5, "cam2": 9, "cam3": 6}[img.name]).num_points2D()
    green = np.array([p.xyz for p in merged.points3D.values() if p.color[1] == 200])
    assert len(green) == scene.num_points3D()
    assert np.abs(green[:, 2]).max() < 1e-6
    merged.update_point_3d_errors()
    assert merged.compute_mean_reprojection_error() < 1e-3
    assert (out / "points.ply").is_file()


def test_merge_with_two_shared_cameras_and_an_extra_one(models, tmp_path):
    from pme_sfm.export.merge_models import main

    tmp, truth, floor, human, scene, cams, poses = models
    # human model with only cam0 and cam1: cam2, cam3 come from the scene model
    two = {n: cams[n] for n in ("cam0", "cam1")}
    joints = np.random.default_rng(1).uniform([-1, -1, 0], [1, 1, 1.8], (40, 3))
    make_model(tmp_path / "human2", two, poses, joints, {n: n for n in two}, [1, 2], (255, 0, 0))
    out = main(tmp_path / "human2", tmp / "scene", tmp_path / "out2")
    info = json.loads((out / "merge.json").read_text())
    assert info["method"] == "rotations+centres"
    assert info["human_from_scene"]["scale"] == pytest.approx(truth.scale, rel=1e-6)
    merged = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert sorted(i.name for i in merged.images.values()) == ["cam0", "cam1", "cam2.png", "cam3.png"]
    extra = {i.name: i for i in merged.images.values()}
    for name in ("cam2", "cam3"):
        img = extra[f"{name}.png"]
        assert img.image_id > 2 and img.camera_id > 2
        np.testing.assert_allclose(img.cam_from_world().rotation.matrix(), poses[name][0], atol=1e-6)
        np.testing.assert_allclose(img.cam_from_world().translation, poses[name][1], atol=1e-5)
    merged.update_point_3d_errors()
    assert merged.compute_mean_reprojection_error() < 1e-3


def test_merge_cli_and_bad_input(models, tmp_path):
    from pme_sfm.export import merge_models

    tmp = models[0]
    parser = argparse.ArgumentParser()
    merge_models.add_arguments(parser)
    args = parser.parse_args([str(tmp / "human"), str(tmp / "scene"), "-o", str(tmp_path / "cli_out"),
                              "--voxel-size", "0.01"])
    assert merge_models.cli(args) == 0
    assert (tmp_path / "cli_out" / "sparse" / "0").is_dir()

    with pytest.raises(InputError, match="not a COLMAP model folder") as e:
        merge_models.main(tmp, tmp / "scene", tmp_path / "x")
    assert str(tmp) in str(e.value)
    with pytest.raises(InputError, match="model folder not found"):
        merge_models.main(tmp / "nope", tmp / "scene", tmp_path / "x")
    # no shared image names
    cams = {"other": Camera("other", "PINHOLE", 640, 480, [500, 500, 319.5, 239.5])}
    pose = {"other": look_at(np.array([5.0, 0, 2]), np.zeros(3))}
    make_model(tmp_path / "lonely", cams, pose, np.zeros((0, 3)), {"other": "other"}, [1], (0, 0, 0))
    with pytest.raises(InputError, match="shares 0 registered image") as e:
        merge_models.main(tmp / "human", tmp_path / "lonely", tmp_path / "x")
    assert str(tmp_path / "lonely") in str(e.value)
    assert not (tmp_path / "x").exists()
