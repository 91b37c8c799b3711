"""`pme-sfm convert`: the real datasets in ../shared/data become scene folders that load back,
with calibrations whose conventions are checked against the data itself."""
from __future__ import annotations

import json
import logging
import shutil

import cv2
import numpy as np
import pytest
from conftest import shared_path

from pme_sfm import cli, skeleton
from pme_sfm.geometry import camera_center
from pme_sfm.datasets import convert, pizza, pose2sim, project_world, shelf
from pme_sfm.errors import InputError
from pme_sfm.scene import Camera, load_scene, read_gt


def look_at_point(poses: dict) -> np.ndarray:
    """The point closest (least squares) to all optical axes [3]."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for R, t in poses.values():
        c, d = camera_center(R, t), R[2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    return np.linalg.solve(A, b)


def scene_cameras_and_gt(root):
    scene = load_scene(root, require_poses=False)
    return scene, read_gt(root)


# ----------------------------------------------------------------------------- Shelf

@pytest.fixture(scope="module")
def shelf_scene(tmp_path_factory):
    src = shared_path("data", "shelf")
    return src, convert.main("shelf", src, tmp_path_factory.mktemp("shelf") / "scene")


def test_shelf_scene_loads_with_5_cameras_and_301_frames(shelf_scene):
    src, root = shelf_scene
    scene = load_scene(root)
    assert scene.camera_names == ["cam0", "cam1", "cam2", "cam3", "cam4"]
    assert scene.frames == list(range(301))
    assert all(len(scene.poses[c]) == 301 for c in scene.camera_names)
    assert {c.model for c in scene.cameras.values()} == {"PINHOLE"}
    assert (scene.cameras["cam0"].width, scene.cameras["cam0"].height) == (1032, 776)
    # Poses are the source files, verbatim (BODY_25; load_scene converts to COCO-17).
    a = src / "openpose" / "cam2" / "000123_keypoints.json"
    assert (root / "poses" / "cam2" / a.name).read_bytes() == a.read_bytes()


def test_shelf_scene_gt_scores_pcp_100_against_itself(shelf_scene):
    from pme_sfm.evaluation.metrics import pcp

    gt = read_gt(shelf_scene[1])
    scores = pcp(gt.joints3d, gt.joints3d, actors=tuple(gt.info["evaluated_actors"]),
                 pred_layout="SHELF15")
    assert scores["average"] == 100.0 and scores["num_frames"] > 250


def test_shelf_gt_joints_are_shelf15_with_the_source_values(shelf_scene):
    src, root = shelf_scene
    gt = read_gt(root)
    assert gt.joint_layout == "SHELF15" and gt.info["evaluated_actors"] == [0, 1, 2]
    assert sorted(gt.joints3d) == list(range(301))
    source = shelf.read_gt(src / "gt_4da.txt")
    for f in (0, 150, 300):
        assert sorted(gt.joints3d[f]) == sorted(source[f])
        for actor, joints in source[f].items():
            assert gt.joints3d[f][actor].shape == (15, 3)
            # PCP of the GT against itself must be 100: same joints, same NaNs, to the written precision.
            np.testing.assert_allclose(gt.joints3d[f][actor], joints, atol=1e-5)
    assert len(gt.cam_from_world) == 5


def test_shelf_identities_match_detections_and_reproject(shelf_scene):
    src, root = shelf_scene
    scene = load_scene(root)
    gt = read_gt(root)
    assert set(gt.identities) == {(c, f) for c in scene.camera_names for f in range(301)}
    i_gt, i_det = shelf.common_joints("SHELF15", "BODY25")
    errors, n_found, n_views = [], 0, 0
    for (cam, f), ids in gt.identities.items():
        raw = shelf.read_openpose_raw(root / "poses" / cam / f"{f:06d}_keypoints.json")
        assert len(ids) == len(raw) == len(scene.poses[cam][f])
        assert len(set(ids[ids >= 0])) == (ids >= 0).sum()  # one detection per GT person
        n_found += (ids >= 0).sum()
        n_views += len(gt.joints3d[f])
        R, t = gt.cam_from_world[cam]
        for det, pid in zip(raw, ids):
            if pid < 0:
                continue
            # Reprojection with the *written* cameras.json + gt/cameras.json.
            px, _ = project_world(scene.cameras[cam], R, t, gt.joints3d[f][pid])
            seen = det[i_det, 2] > 0
            errors.append(np.linalg.norm(det[i_det][seen, :2] - px[i_gt][seen], axis=1).mean())
    # README: 93% of GT person-views found, median per-person joint error 13.6 px.
    assert 0.9 < n_found / n_views <= 1.0
    assert 10 < np.median(errors) < 18
    assert gt.info["identity_matching"]["detections_with_gt_id"] == n_found


def test_assign_identities_hungarian_with_gate():
    rng = np.random.default_rng(3)
    gt_px = {7: rng.uniform(100, 400, (15, 2)), 9: rng.uniform(500, 900, (15, 2))}
    gt_px[7][:, 1] = np.linspace(100, 500, 15)  # 400 px tall
    gt_px[9][:, 1] = np.linspace(100, 500, 15)
    i_gt, i_det = shelf.common_joints("SHELF15", "BODY25")

    def detection(px, noise):
        det = np.zeros((25, 3))
        det[i_det, :2] = px[i_gt] + rng.normal(0, noise, (len(i_gt), 2))
        det[i_det, 2] = 0.8
        return det

    far = detection(gt_px[9] + [2000, 0], 1)  # nobody there
    dets = np.stack([detection(gt_px[9], 3), far, detection(gt_px[7], 3)])
    ids, err = shelf.assign_identities(dets, gt_px)
    assert ids.tolist() == [9, -1, 7]
    assert np.isnan(err[1]) and (err[[0, 2]] < 10).all()
    # A fragment with too few joints gets no id, even on top of a person.
    frag = detection(gt_px[7], 1)
    frag[i_det[3:], 2] = 0
    assert shelf.assign_identities(frag[None], gt_px)[0].tolist() == [-1]


def test_shelf_bad_gt_file_names_it(tmp_path):
    src = shared_path("data", "shelf")
    bad = tmp_path / "gt_4da.txt"
    bad.write_text((src / "gt_4da.txt").read_text()[:5000])
    with pytest.raises(InputError, match="gt_4da.txt"):
        shelf.read_gt(bad)


# ----------------------------------------------------------------------------- Panoptic

@pytest.mark.parametrize("noise_px", [0.0, 2.0])
def test_panoptic_projects_gt_into_spread_hd_cameras(tmp_path, noise_px):
    src = shared_path("data", "panoptic", "160906_band1")
    root = convert.main("panoptic", src, tmp_path / "scene", {"noise_px": noise_px, "seed": 1})
    scene = load_scene(root)
    gt = read_gt(root)
    assert len(scene.cameras) == 5 and scene.frames == [168, 169]
    assert {c.model for c in scene.cameras.values()} == {"OPENCV"}
    assert gt.joint_layout == "COCO17" and sorted(gt.joints3d[168]) == [0, 1, 2]
    # Spread around: neighbouring azimuths (about the vertical, -y) differ by > 36 degrees.
    C = np.array([camera_center(*gt.cam_from_world[c]) for c in scene.camera_names])
    C -= C.mean(axis=0)
    az = np.sort(np.degrees(np.arctan2(C[:, 0], C[:, 2])))
    assert np.diff(np.r_[az, az[0] + 360]).min() > 36
    residuals = []
    for (cam, f), ids in gt.identities.items():
        kps = scene.poses[cam][f].keypoints
        assert len(ids) == len(kps) and sorted(ids) == sorted(set(ids))
        R, t = gt.cam_from_world[cam]
        for kp, pid in zip(kps, ids):
            px, _ = project_world(scene.cameras[cam], R, t, gt.joints3d[f][pid])
            seen = kp[:, 2] > 0
            assert seen.sum() >= 5 and np.isfinite(px[seen]).all()
            residuals.append(kp[seen, :2] - px[seen])
    residuals = np.concatenate(residuals)
    if noise_px == 0:
        assert np.abs(residuals).max() < 0.01  # 3-decimal rounding in the JSON
    else:
        assert 1.7 < residuals.std() < 2.3


def test_panoptic_named_cameras_and_bad_name(tmp_path):
    src = shared_path("data", "panoptic", "160906_band1")
    root = convert.main("panoptic", src, tmp_path / "s", {"cameras": ["00_03", "00_16"],
                                                           "camera_model": "FULL_OPENCV"})
    cams = load_scene(root).cameras
    assert sorted(cams) == ["00_03", "00_16"] and cams["00_03"].model == "FULL_OPENCV"
    assert cams["00_03"].params[8] == pytest.approx(-0.0371786)  # k3 kept
    with pytest.raises(InputError, match="00_99"):
        convert.main("panoptic", src, tmp_path / "t", {"cameras": ["00_99"]})


# ----------------------------------------------------------------------------- Pizza

def test_pizza_intrinsics_follow_the_image_mapping(tmp_path):
    src = shared_path("data", "panoptic_pizza")
    root = convert.main("pizza", src, tmp_path / "scene")
    scene, gt = scene_cameras_and_gt(root)
    assert scene.camera_names == [f"view_{i}" for i in range(5)] and not scene.poses
    entries = json.loads((src / "calibration.json").read_text())["customized_sequence"]
    rng = np.random.default_rng(0)
    for name, entry in zip(scene.camera_names, entries):
        cam = scene.cameras[name]
        assert (cam.width, cam.height, cam.model) == (960, 512, "FULL_OPENCV")
        image = cv2.imread(str(scene.media(name) / "000000.jpg"))
        assert image.shape == (512, 960, 3)
        # Project in the original 1920x1080 camera, then map: the scaled camera must agree
        # (distortion is in normalised coordinates, so it survives the rescale).
        k, p = np.ravel(entry["k"]), np.ravel(entry["p"])
        original = Camera("o", "FULL_OPENCV", 1920, 1080, [entry["fx"], entry["fy"], entry["cx"], entry["cy"],
                                                           k[0], k[1], p[0], p[1], k[2], 0, 0, 0])
        pts = np.c_[rng.uniform(-0.5, 0.5, (50, 2)), np.ones(50)]
        np.testing.assert_allclose(cam.project(pts), pizza.image_from_original_px(original.project(pts)),
                                   atol=1e-6)
    # t = -R C with C the camera centre in mm -> metres.
    R, t = gt.cam_from_world["view_1"]
    np.testing.assert_allclose(camera_center(R, t), np.ravel(entries[1]["T"]) / 1000, atol=1e-9)


def test_pizza_cameras_look_at_one_place_in_the_room(tmp_path):
    src = shared_path("data", "panoptic_pizza")
    cameras, poses = pizza.read_calibration(src / "calibration.json")
    X = look_at_point(poses)
    assert 0.5 < X[2] < 1.5  # z up, around chest height (the table with the pizza)
    for name, cam in cameras.items():
        px, depth = project_world(cam, *poses[name], X[None])
        assert depth[0] > 1.0
        assert abs(px[0, 0] - 480) < 0.15 * 960 and abs(px[0, 1] - 256) < 0.15 * 512
        # Cameras 2-5 m away from the look-at point, at 1.5-3.5 m height: Panoptic's dome.
        C = camera_center(*poses[name])
        assert 2.0 < np.linalg.norm(C - X) < 5.0 and 1.4 < C[2] < 3.5


# ----------------------------------------------------------------------------- Pose2Sim

def test_pose2sim_qualisys_cameras_look_at_the_person(tmp_path):
    src = shared_path("data", "pose2sim_single")
    root = convert.main("pose2sim", src, tmp_path / "scene", {"media": "symlink"})
    scene, gt = scene_cameras_and_gt(root)
    assert scene.camera_names == ["cam01", "cam02", "cam03", "cam04"]
    C = np.array([camera_center(*gt.cam_from_world[c]) for c in scene.camera_names])
    centroid = C.mean(axis=0)
    X = look_at_point(gt.cam_from_world)
    for name, cam in scene.cameras.items():
        video = scene.media(name)
        assert video.is_symlink() and video.resolve() == (src / "videos" / f"{name}.mp4").resolve()
        assert pose2sim.video_size(video) == (cam.width, cam.height)
        # Portrait video; the principal point near its centre.
        assert cam.height == 1920 and cam.width in (1080, 1088)
        assert abs(cam.params[2] - cam.width / 2) < 0.05 * cam.width
        assert abs(cam.params[3] - cam.height / 2) < 0.05 * cam.height
        R, t = gt.cam_from_world[name]
        assert (R @ centroid + t)[2] > 1.0  # the centroid of the camera centres is in front
        px, _ = project_world(cam, R, t, X[None])
        assert 0 < px[0, 0] < cam.width and 0 < px[0, 1] < cam.height
        assert np.linalg.det(R) == pytest.approx(1.0)
    # The cameras surround the person: seen from X, their azimuths leave no gap over 180 deg.
    az = np.sort(np.degrees(np.arctan2(C[:, 1] - X[1], C[:, 0] - X[0])))
    assert np.diff(np.r_[az, az[0] + 360]).max() < 180


def test_pose2sim_bad_qca_names_it(tmp_path):
    bad = tmp_path / "Calib.qca.txt"
    bad.write_text("<calibration><cameras><camera serial='x'/></cameras>")
    with pytest.raises(InputError, match="Calib.qca.txt"):
        pose2sim.read_qca(bad)


# ----------------------------------------------------------------------------- the CLI

def test_cli_convert_and_errors(tmp_path, caplog):
    src = shared_path("data", "panoptic_pizza")
    out = tmp_path / "scene"
    assert cli.main(["convert", "pizza", str(src), str(out)]) == 0
    assert len(load_scene(out, require_poses=False).cameras) == 5
    with caplog.at_level(logging.ERROR):
        assert cli.main(["convert", "pizza", str(src), str(out)]) == 2  # exists, no --overwrite
        assert cli.main(["convert", "pizza", str(src), str(out), "--overwrite"]) == 0
        assert cli.main(["convert", "pizza", str(src), str(out), "--overwrite", "--noise-px", "1"]) == 2
        assert "--noise-px" in caplog.text
        broken = tmp_path / "broken"
        shutil.copytree(src, broken)
        (broken / "calibration.json").unlink()
        assert cli.main(["convert", "pizza", str(broken), str(tmp_path / "o")]) == 2
        assert str(broken / "calibration.json") in caplog.text
        (broken / "calibration.json").write_text("{not json")
        assert cli.main(["convert", "pizza", str(broken), str(tmp_path / "o")]) == 2
        assert "malformed JSON" in caplog.text
    assert not (tmp_path / "o").exists()


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["convert", "--help"])
    assert e.value.code == 0
    assert "--num-cameras" in capsys.readouterr().out


def test_unknown_config_key_is_an_error(tmp_path):
    with pytest.raises(InputError, match="gate"):
        convert.main("shelf", tmp_path, tmp_path / "o", {"gate": 1})
    with pytest.raises(InputError, match="unknown dataset"):
        convert.main("campus", tmp_path, tmp_path / "o")


def test_common_joints_pair_only_same_names():
    i_a, i_b = shelf.common_joints("SHELF15", "BODY25")
    names_a = [skeleton.LAYOUTS["SHELF15"][i] for i in i_a]
    assert names_a == [skeleton.LAYOUTS["BODY25"][j] for j in i_b] and len(names_a) == 12
