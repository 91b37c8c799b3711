"""Background SIFT on rendered synthetic views: masking, matching, database rows, SIFT-only SfM."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pme_sfm.errors import InputError
from pme_sfm.scene import Camera, GroundTruth, PoseFrame, write_scene
from pme_sfm.synth.render import default_planes, distance_to_planes, render_background
from pme_sfm.synth.rig import look_at

pycolmap = pytest.importorskip("pycolmap")
cv2 = pytest.importorskip("cv2")


def arc_rig(yaws_deg=(0, 30, 60), width=960, height=540, dist_m=6.0, height_m=2.5):
    """Cameras on an arc around the origin, all looking at (0, 0, 0.5)."""
    cams, poses = {}, {}
    for i, yaw in enumerate(np.radians(yaws_deg)):
        center = np.array([dist_m * np.cos(yaw), dist_m * np.sin(yaw), height_m])
        name = f"cam{i}"
        poses[name] = look_at(center, np.array([0.0, 0.0, 0.5]))
        cams[name] = Camera(name, "PINHOLE", width, height, [0.73 * width, 0.73 * width,
                                                            (width - 1) / 2, (height - 1) / 2])
    return cams, poses


@pytest.fixture(scope="module")
def views():
    cams, poses = arc_rig()
    images = {n: render_background(c, *poses[n], seed=3) for n, c in cams.items()}
    return cams, poses, images


def epipolar_errors_px(cam_a, pose_a, cam_b, pose_b, xy_a, xy_b):
    """Distance (pixels of b) of xy_b to the epipolar lines of xy_a under the true poses."""
    (Ra, ta), (Rb, tb) = pose_a, pose_b
    R = Rb @ Ra.T
    t = tb - R @ ta
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = np.linalg.inv(cam_b.K).T @ tx @ R @ np.linalg.inv(cam_a.K)
    ha, hb = np.c_[xy_a, np.ones(len(xy_a))], np.c_[xy_b, np.ones(len(xy_b))]
    lines = ha @ F.T
    return np.abs(np.sum(lines * hb, axis=1)) / np.linalg.norm(lines[:, :2], axis=1)


@pytest.mark.slow
def test_render_is_deterministic_and_matches_geometry(views):
    cams, poses, images = views
    cam = cams["cam0"]
    again, depth = render_background(cam, *poses["cam0"], seed=3, return_depth=True)
    assert np.array_equal(again, images["cam0"])
    assert not np.array_equal(render_background(cam, *poses["cam0"], seed=4, scale=0.25),
                              render_background(cam, *poses["cam0"], seed=3, scale=0.25))
    # back-project pixels with the depth: they lie on the rendered surfaces
    R, t = poses["cam0"]
    v, u = np.mgrid[0:cam.height:37, 0:cam.width:41]
    z = depth[v, u].ravel()
    rays = np.c_[(u.ravel() - cam.K[0, 2]) / cam.K[0, 0], (v.ravel() - cam.K[1, 2]) / cam.K[1, 1],
                 np.ones(z.size)]
    X = (rays * z[:, None] - t) @ R
    ok = np.isfinite(z)
    assert ok.mean() > 0.9
    assert distance_to_planes(X[ok], default_planes()).max() < 1e-3


@pytest.mark.slow
def test_sift_found_and_none_on_masked_people(views):
    from pme_sfm.reconstruction.scene_features import extract_sift, people_mask

    cams, _, images = views
    cam = cams["cam0"]
    # one person standing in the middle of the view (COCO-17 joints spread over a box)
    kp = np.zeros((1, 17, 3))
    kp[0, :, 0] = np.linspace(420, 520, 17)
    kp[0, :, 1] = np.linspace(150, 420, 17)
    kp[0, :, 2] = 0.9
    mask = people_mask((cam.width, cam.height), [PoseFrame(kp)], margin_px=10, margin_rel=0.1)
    x0, x1 = 420 - 10 - 10, 520 + 10 + 10     # box grown by margin_px + margin_rel * size
    y0, y1 = 150 - 10 - 27, 420 + 10 + 27
    assert mask[y0 + 2:y1 - 2, x0 + 2:x1 - 2].all() and not mask[:, :x0 - 2].any()

    free = extract_sift(images["cam0"])
    masked = extract_sift(images["cam0"], mask)

    def inside(f):
        x, y = f.keypoints.T
        return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)

    assert len(free) > 1000
    assert inside(free).sum() > 50          # there are features where the person is
    assert inside(masked).sum() == 0
    assert len(masked) > 0.7 * len(free)
    assert masked.descriptors.dtype == np.uint8 and masked.descriptors.shape == (len(masked), 128)
    assert np.all(masked.scales > 0)


@pytest.mark.slow
def test_matches_are_geometrically_correct(views):
    from pme_sfm.reconstruction.scene_features import extract_sift, match_features

    cams, poses, images = views
    feats = {n: extract_sift(images[n]) for n in ("cam0", "cam1")}
    raw = match_features(feats, None, {"verify": False})[("cam0", "cam1")]
    verified = match_features(feats, cams, {"verify": True})[("cam0", "cam1")]
    for m, good_share in ((raw, 0.9), (verified, 0.98)):
        err = epipolar_errors_px(cams["cam0"], poses["cam0"], cams["cam1"], poses["cam1"],
                                 feats["cam0"].keypoints[m[:, 0]], feats["cam1"].keypoints[m[:, 1]])
        assert len(m) > 200
        assert np.mean(err < 1.5) > good_share, np.percentile(err, [50, 90])
    assert len(verified) <= len(raw)
    # mutual check: no feature used twice
    assert len(np.unique(raw[:, 0])) == len(raw) == len(np.unique(raw[:, 1]))


def _empty_database(path, cams):
    image_ids = {}
    with pycolmap.Database.open(str(path)) as db:
        for i, (name, cam) in enumerate(cams.items(), 1):
            db.write_camera(cam.to_pycolmap(camera_id=i), use_camera_id=True)
            db.write_image(pycolmap.Image(name=name, camera_id=i, image_id=i), use_image_id=True)
            image_ids[name] = i
    return image_ids


@pytest.mark.slow
def test_sift_rows_in_the_database_pass_colmaps_verification(views, tmp_path):
    from pme_sfm.reconstruction.scene_features import extract_sift, match_features, write_scene_features

    cams, _, images = views
    names = ["cam0", "cam1"]
    feats = {n: extract_sift(images[n], config={"max_num_features": 2000}) for n in names}
    matches = match_features(feats, cams)
    db_path = tmp_path / "database.db"
    image_ids = _empty_database(db_path, {n: cams[n] for n in names})
    write_scene_features(db_path, image_ids, feats, matches)
    with pycolmap.Database.open(str(db_path)) as db:
        for n in names:
            kp = np.asarray(db.read_keypoints(image_ids[n]))
            assert kp.shape == (len(feats[n]), 6)
            np.testing.assert_allclose(kp[:, :2] - 0.5, feats[n].keypoints, atol=1e-3)
            desc = db.read_descriptors(image_ids[n])
            assert desc.type == pycolmap.FeatureExtractorType.SIFT
            assert np.array_equal(np.asarray(desc.data), feats[n].descriptors)
        m = np.asarray(db.read_matches(image_ids["cam0"], image_ids["cam1"]))
        assert np.array_equal(m, matches[("cam0", "cam1")])
    with pytest.raises(ValueError, match="already has keypoints"):
        write_scene_features(db_path, image_ids, feats, {})

    # COLMAP's own verification runs over the rows (UNDEFINED descriptors would abort here)
    pycolmap.geometric_verification(str(db_path))
    with pycolmap.Database.open(str(db_path)) as db:
        assert db.num_verified_image_pairs() == 1


def test_background_median_removes_moving_people():
    from pme_sfm.reconstruction.scene_features import background_image, select_frames

    rng = np.random.default_rng(0)
    bg = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    frames = []
    for k in range(7):
        f = bg.copy()
        f[10:40, 5 + 10 * k:15 + 10 * k] = 0     # a "person" walking across
        frames.append(f)
    assert np.array_equal(background_image(frames), bg)
    assert select_frames(list(range(100)), {"frames": "median", "num_frames": 5}) == [0, 25, 50, 74, 99]
    assert select_frames(list(range(10)), {"frames": 3, "num_frames": 5}) == [3]
    with pytest.raises(InputError, match="frames=42"):
        select_frames(list(range(10)), {"frames": 42, "num_frames": 5})


def _write_scene(root, cams, poses, seed=3, people=True):
    """cameras.json + images/<camera>/000000.png (+ poses/ with one person per view) + gt/."""
    poses_json = {}
    if people:
        kp = np.zeros((1, 17, 3))
        kp[0, :, 0] = np.linspace(430, 530, 17)
        kp[0, :, 1] = np.linspace(200, 400, 17)
        kp[0, :, 2] = 0.9
        poses_json = {n: {0: PoseFrame(kp)} for n in cams}
    write_scene(root, cams, poses_json, gt=GroundTruth(cam_from_world=poses))
    for n, c in cams.items():
        (root / "images" / n).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "images" / n / "000000.png"), render_background(c, *poses[n], seed=seed))
    return root


@pytest.mark.slow
def test_the_sift_only_baseline_tool_registers_close_cameras(tmp_path):
    import subprocess
    import sys

    from pme_sfm.evaluation.metrics import camera_errors

    cams, poses = arc_rig((0, 25, 50), width=640, height=360)
    root = _write_scene(tmp_path / "scene", cams, poses)
    tool = Path(__file__).resolve().parents[1] / "tools" / "sift_baseline.py"
    proc = subprocess.run([sys.executable, str(tool), str(root), str(tmp_path / "out")], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    model = tmp_path / "out" / "sparse" / "0"
    assert proc.stdout.strip() == str(model)
    assert (tmp_path / "out" / "database.db").is_file()
    rec = pycolmap.Reconstruction(str(model))
    est = {img.name: (img.cam_from_world().rotation.matrix(), np.asarray(img.cam_from_world().translation))
           for img in rec.images.values() if img.has_pose}
    assert sorted(est) == sorted(cams)
    for cam in rec.cameras.values():  # intrinsics held fixed (COLMAP's principal point +0.5)
        assert cam.params[0] == pytest.approx(cams["cam0"].params[0])
    err = camera_errors(est, poses)
    assert err["position_rel_max"] < 0.05, err["per_camera"]
    assert err["rotation_deg_max"] < 5.0, err["per_camera"]
    pts = err["similarity"].apply(np.array([p.xyz for p in rec.points3D.values()]))
    assert rec.num_points3D() > 300
    assert np.median(distance_to_planes(pts)) < 0.5
    colors = np.array([p.color for p in rec.points3D.values()])
    assert colors.std() > 10      # coloured from the images, not left black


def test_scene_without_media_is_an_input_error(tmp_path):
    from pme_sfm.reconstruction.scene_features import extract_scene_features

    cams, poses = arc_rig((0, 30))
    write_scene(tmp_path / "scene", cams, {}, gt=GroundTruth(cam_from_world=poses))
    with pytest.raises(InputError, match="no videos/ or images/"):
        extract_scene_features(tmp_path / "scene")
    with pytest.raises(InputError, match="scene features: unknown option"):
        extract_scene_features(tmp_path / "scene", {"bogus": 1})
