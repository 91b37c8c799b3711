"""The scene folder contract: reading, validation errors, layouts, atomic writing."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pme_sfm import skeleton
from pme_sfm.errors import InputError
from pme_sfm.scene import (Camera, GroundTruth, PoseFrame, frame_index_from_name, load_scene,
                           pose_frame_indices, read_gt, read_identities, read_skeletons, write_identities,
                           write_scene, write_skeletons)

CAMERAS = {"cameras": {"left": {"model": "PINHOLE", "width": 640, "height": 480,
                                "params": [500.0, 500.0, 319.5, 239.5]},
                       "right": {"model": "OPENCV", "width": 640, "height": 480,
                                 "params": [520.0, 510.0, 320.0, 240.0, 0.01, -0.002, 0.0, 0.0]}}}


def person(n_joints: int, x0: float = 100.0, feature=None) -> dict:
    kp = []
    for j in range(n_joints):
        kp += [x0 + j, 200.0 + 2 * j, 0.9]
    entry = {"pose_keypoints_2d": kp}
    if feature is not None:
        entry["feature"] = feature
    return entry


def make_scene(tmp_path, people_by_cam=None, cameras=CAMERAS):
    root = tmp_path / "scene"
    (root / "poses").mkdir(parents=True)
    if cameras is not None:
        (root / "cameras.json").write_text(json.dumps(cameras))
    people_by_cam = people_by_cam or {"left": [person(25)], "right": [person(17), person(18, 300)]}
    for cam, people in people_by_cam.items():
        d = root / "poses" / cam
        d.mkdir()
        (d / "clip_000007_keypoints.json").write_text(json.dumps({"people": people}))
    return root


def test_reads_layouts_by_keypoint_count(tmp_path):
    scene = load_scene(make_scene(tmp_path))
    assert scene.camera_names == ["left", "right"]
    assert scene.frames == [7]  # the last integer in the file name
    left = scene.poses["left"][7].keypoints
    assert left.shape == (1, 17, 3)
    # BODY_25 index 5 is the left shoulder -> COCO-17 index 5; BODY_25 index 2 (r_shoulder) -> 6
    assert left[0, skeleton.JOINT_INDEX["l_shoulder"], 0] == 105.0
    assert left[0, skeleton.JOINT_INDEX["r_shoulder"], 0] == 102.0
    right = scene.poses["right"][7].keypoints
    assert right.shape == (2, 17, 3)
    assert right[0, 0, 0] == 100.0  # COCO-17 kept as is
    # COCO-18 index 15 is the left eye
    assert right[1, skeleton.JOINT_INDEX["l_eye"], 0] == 315.0
    assert not scene.has_features


def test_features_are_read(tmp_path):
    root = make_scene(tmp_path, {"left": [person(17, feature=[0.6, 0.8])],
                                 "right": [person(17, feature=[1.0, 0.0])]})
    scene = load_scene(root)
    assert scene.has_features
    np.testing.assert_allclose(scene.poses["left"][7].features, [[0.6, 0.8]])


@pytest.mark.parametrize("mutate, message", [
    (lambda root: (root / "cameras.json").unlink(), "cameras.json: missing"),
    (lambda root: (root / "cameras.json").write_text("{not json"), "malformed JSON"),
    (lambda root: (root / "poses" / "ghost").mkdir(), "'ghost' is not in"),
    (lambda root: (root / "poses" / "left" / "clip_000007_keypoints.json").write_text(
        json.dumps({"people": [{"pose_keypoints_2d": [1.0] * 30}]})), "30 values"),
    (lambda root: (root / "poses" / "left" / "clip_000007_keypoints.json").write_text(
        '{"people": [{"pose_keypoints_2d": [' + ",".join(["NaN"] * 51) + "]}]}"), "not finite numbers"),
    (lambda root: (root / "cameras.json").write_text(json.dumps(
        {"cameras": {"left": {"model": "FISHY", "width": 1, "height": 1, "params": []}}})),
     "unknown camera model 'FISHY'"),
    (lambda root: (root / "cameras.json").write_text(json.dumps(
        {"cameras": {"left": {"model": "PINHOLE", "width": 640, "height": 480, "params": [1, 2]}}})),
     "needs 4 finite numbers"),
    (lambda root: (root / "poses" / "left" / "clip_000007_keypoints.json").write_text(
        json.dumps({"people": [person(17, feature=[1.0]), person(17)]})), "some people carry a feature"),
])
def test_bad_input_names_the_file(tmp_path, mutate, message):
    root = make_scene(tmp_path)
    mutate(root)
    with pytest.raises(InputError, match=message) as err:
        load_scene(root)
    assert str(root) in str(err.value)


def test_frame_number_is_the_last_integer(tmp_path):
    from pathlib import Path
    assert frame_index_from_name(Path("cam2_000123_keypoints.json")) == 123
    assert frame_index_from_name(Path("42.json")) == 42
    with pytest.raises(InputError, match="no frame number"):
        frame_index_from_name(Path("keypoints.json"))


def test_write_scene_round_trip_and_gt(tmp_path):
    cams = {"a": Camera("a", "PINHOLE", 100, 80, [90, 90, 49.5, 39.5])}
    kps = np.random.default_rng(0).uniform(0, 80, (2, 17, 3)).round(3)
    feats = np.array([[1.0, 0.0], [0.0, 1.0]])
    gt = GroundTruth(cam_from_world={"a": (np.eye(3), np.array([0, 0, 5.0]))},
                     joints3d={0: {3: np.ones((17, 3))}},
                     identities={("a", 0): np.array([3, -1])}, info={"seed": 1})
    root = write_scene(tmp_path / "s", cams, {"a": {0: PoseFrame(kps, feats)}}, gt=gt)
    scene = load_scene(root)
    np.testing.assert_allclose(scene.poses["a"][0].keypoints, kps, atol=1e-3)
    np.testing.assert_allclose(scene.poses["a"][0].features, feats)
    back = read_gt(root)
    assert back.info == {"seed": 1} and back.joint_layout == "COCO17"
    np.testing.assert_allclose(back.cam_from_world["a"][1], [0, 0, 5])
    np.testing.assert_array_equal(back.identities[("a", 0)], [3, -1])
    assert set(back.joints3d[0]) == {3}
    assert not list(tmp_path.glob(".tmp-*")), "no temporary folder is left behind"


def test_one_frame_is_read_alone_and_the_features_can_be_dropped(tmp_path):
    """A picture of one frame reads that frame's files only; the stages after matching drop the
    re-ID features of the scene the pipeline read once."""
    cams = {"a": Camera("a", "PINHOLE", 100, 80, [90, 90, 49.5, 39.5]),
            "b": Camera("b", "PINHOLE", 100, 80, [90, 90, 49.5, 39.5])}
    kps = np.random.default_rng(0).uniform(0, 80, (1, 17, 3)).round(3)
    feats = np.array([[1.0, 0.0]])
    root = write_scene(tmp_path / "s", cams, {"a": {f: PoseFrame(kps + f, feats) for f in (7, 3, 12)},
                                              "b": {f: PoseFrame(kps, feats) for f in (3, 20)}})
    assert pose_frame_indices(root) == [3, 7, 12, 20]
    one = load_scene(root, frames={7})
    assert one.frames == [7] and list(one.poses["b"]) == []
    np.testing.assert_allclose(one.poses["a"][7].keypoints, kps + 7, atol=1e-3)
    lean = load_scene(root).without_features()
    assert lean.frames == [3, 7, 12, 20] and not lean.has_features
    np.testing.assert_allclose(lean.poses["a"][12].keypoints, kps + 12, atol=1e-3)
    assert pose_frame_indices(tmp_path / "no_scene") == []


def test_failed_write_leaves_nothing(tmp_path):
    cams = {"a": Camera("a", "PINHOLE", 100, 80, [90, 90, 49.5, 39.5])}
    bad = {"a": {0: "not a PoseFrame"}}
    with pytest.raises(AttributeError):
        write_scene(tmp_path / "s", cams, bad)
    assert list(tmp_path.iterdir()) == []


def test_identities_and_skeletons_round_trip(tmp_path):
    ids = {("cam1", 3): np.array([0, -1, 2]), ("cam0", 3): np.array([], int)}
    back = read_identities(write_identities(tmp_path / "identities.jsonl", ids))
    assert list(back) == [("cam0", 3), ("cam1", 3)]
    np.testing.assert_array_equal(back[("cam1", 3)], [0, -1, 2])
    joints = np.arange(51, dtype=float).reshape(17, 3)
    joints[4] = np.nan
    sk = read_skeletons(write_skeletons(tmp_path / "skeletons.jsonl", {5: {1: joints}}))
    np.testing.assert_allclose(sk[5][1], joints)
    line = (tmp_path / "skeletons.jsonl").read_text().splitlines()[0]
    assert '"joints":[[0.0,1.0,2.0]' in line and "null" in line


def test_camera_projection_and_pycolmap_convention():
    cam = Camera("c", "OPENCV", 640, 480, [500, 500, 319.5, 239.5, 0.05, 0, 0, 0])
    pts = np.array([[0.1, -0.2, 2.0], [0.0, 0.0, 3.0]])
    px = cam.project(pts)
    np.testing.assert_allclose(px[1], [319.5, 239.5])
    np.testing.assert_allclose(cam.undistort_to_normalized(px), pts[:, :2] / pts[:, 2:], atol=1e-6)
    colmap_cam = cam.to_pycolmap()
    # COLMAP puts the centre of the top-left pixel at (0.5, 0.5)
    np.testing.assert_allclose(colmap_cam.principal_point_x, 320.0)
    # COLMAP projects the same point 0.5 px further right/down than OpenCV
    np.testing.assert_allclose(colmap_cam.img_from_cam(pts[:1]), px[:1] + 0.5, atol=1e-6)
    np.testing.assert_allclose(colmap_cam.img_from_cam(pts[1:]), [[320.0, 240.0]])


@pytest.mark.parametrize("layout", ["BODY25", "COCO18", "SHELF15", "PANOPTIC19"])
def test_every_layout_maps_its_body_joints(layout):
    index = skeleton.coco17_index_map(layout)
    names = skeleton.LAYOUTS[layout]
    for coco_i, src_i in enumerate(index):
        if src_i >= 0:
            assert names[src_i] == skeleton.COCO17_JOINTS[coco_i]
    # all 12 limb joints exist in every layout
    assert (index[list(skeleton.BODY_JOINTS)] >= 0).all()
    out = skeleton.to_coco17(np.ones((len(names), 3)), layout, missing=np.nan)
    assert out.shape == (17, 3)


def test_outputs_get_the_usual_permissions(tmp_path):
    import os
    import stat

    from pme_sfm.atomic import atomic_dir, write_json

    mask = os.umask(0o022)
    try:
        with atomic_dir(tmp_path / "out") as tmp:
            write_json(tmp / "a.json", {"x": 1})
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "out" / "a.json").stat().st_mode) == 0o644


def test_staged_outputs_keep_other_stages_files(tmp_path):
    from pme_sfm.atomic import staged_outputs, write_json

    out = tmp_path / "out"
    with staged_outputs(out) as tmp:  # the matching stage
        (tmp / "identities.jsonl").write_text("{}\n")
    with staged_outputs(out) as tmp:
        (tmp / "sparse").mkdir()
        write_json(tmp / "report.json", {"ok": True})
    assert (out / "identities.jsonl").is_file() and (out / "sparse").is_dir()
    assert (out / "report.json").is_file()
    with pytest.raises(RuntimeError):
        with staged_outputs(out) as tmp:
            write_json(tmp / "skeletons.jsonl", {})
            raise RuntimeError("interrupted")
    assert not (out / "skeletons.jsonl").exists(), "a failed stage publishes nothing"
    with pytest.raises(FileExistsError, match="report.json"):
        with staged_outputs(out, overwrite=False) as tmp:
            write_json(tmp / "report.json", {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"], "no temporary folders left"
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp")], "no temporary folders left"


def test_compressed_writes_survive_pycolmap():
    """pycolmap 4.2.1 aborts Python's zlib when loaded first; importing pme_sfm prevents it."""
    import subprocess
    import sys

    code = ("import pme_sfm, pycolmap, io, numpy as np; "
            "np.savez_compressed(io.BytesIO(), a=np.zeros(10000)); print('ok')")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-500:]
