"""The `detect` stage and media reading, on a few real Pose2Sim video frames and the pizza views."""
from __future__ import annotations

import argparse
import json
import logging
import os
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from pme_sfm.detect import detect_people
from pme_sfm.errors import InputError
from pme_sfm.detect.media import open_media
from pme_sfm.scene import load_scene

VIDEO_SIZES = {"cam01": (1080, 1920), "cam03": (1088, 1920)}  # decoded (width, height)


def write_cameras(root: Path, sizes: dict[str, tuple[int, int]]) -> None:
    cams = {c: {"model": "OPENCV", "width": w, "height": h,
                "params": [1.1 * max(w, h), 1.1 * max(w, h), (w - 1) / 2, (h - 1) / 2, 0, 0, 0, 0]}
            for c, (w, h) in sizes.items()}
    root.mkdir(parents=True, exist_ok=True)
    (root / "cameras.json").write_text(json.dumps({"cameras": cams}))


@pytest.fixture
def video_scene(tmp_path):
    videos = shared_path("data", "pose2sim_single", "videos")
    root = tmp_path / "scene"
    (root / "videos").mkdir(parents=True)
    for cam in VIDEO_SIZES:
        os.symlink(videos / f"{cam}.mp4", root / "videos" / f"{cam}.mp4")
    write_cameras(root, VIDEO_SIZES)
    return root


@pytest.fixture
def pizza_scene(tmp_path):
    views = shared_path("data", "panoptic_pizza")
    root = tmp_path / "pizza"
    for v in range(5):
        (root / "images" / f"view_{v}").mkdir(parents=True)
        os.symlink(views / f"view_{v}.jpg", root / "images" / f"view_{v}" / "000000.jpg")
    write_cameras(root, {f"view_{v}": (960, 512) for v in range(5)})
    return root


@pytest.fixture(scope="module")
def models_dir():
    return shared_path("models")


@pytest.mark.slow
def test_detect_videos_writes_poses_the_scene_reader_accepts(video_scene, models_dir):
    out = detect_people.main(video_scene, {"models_dir": models_dir, "max_frames": 2, "every": 3,
                                           "progress": False})
    assert out == video_scene / "poses"
    assert sorted(p.name for p in (out / "cam01").iterdir()) == ["000000.json", "000003.json"]
    scene = load_scene(video_scene)
    assert scene.frames == [0, 3] and scene.has_features
    for cam, frames in scene.poses.items():
        w, h = VIDEO_SIZES[cam]
        for pf in frames.values():
            assert len(pf) >= 1 and pf.features.shape == (len(pf), 256)
            np.testing.assert_allclose(np.linalg.norm(pf.features, axis=1), 1.0, atol=1e-3)
            # The walking subject is the biggest, most confident skeleton in every view.
            best = pf.keypoints[np.argmax(pf.keypoints[:, :, 2].mean(1))]
            seen = best[best[:, 2] > 0.3]
            assert len(seen) >= 12
            assert (seen[:, 0] >= 0).all() and (seen[:, 0] < w).all() and (seen[:, 1] < h).all()
            assert np.ptp(seen[:, 1]) > 0.25 * h  # a whole standing body, not a fragment
    # Same person, consecutive processed frames: near-identical re-ID features.
    f0, f3 = scene.poses["cam03"][0], scene.poses["cam03"][3]
    assert float(f0.features[0] @ f3.features[0]) > 0.8
    with pytest.raises(FileExistsError, match="overwrite"):
        detect_people.main(video_scene, {"models_dir": models_dir, "max_frames": 1})


@pytest.mark.slow
def test_detect_image_sequences_with_color_histogram_and_overlays(pizza_scene, models_dir, tmp_path):
    from pme_sfm.export.overlays import draw_overlays
    from pme_sfm.export.palette import identity_bgr

    detect_people.main(pizza_scene, {"models_dir": models_dir, "reid": "color_histogram", "progress": False})
    scene = load_scene(pizza_scene)
    assert set(scene.poses) == {f"view_{v}" for v in range(5)}
    for frames in scene.poses.values():
        assert set(frames) == {0} and 3 <= len(frames[0]) <= 6
        assert frames[0].features.shape[1] == 5 * 64
    ids = {(cam, 0): np.arange(len(frames[0])) - 1 for cam, frames in scene.poses.items()}
    written = draw_overlays(pizza_scene, ids, tmp_path / "overlays")
    assert [p.name for p in written] == [f"view_{v}_000000.jpg" for v in range(5)] + ["all_views.jpg"]
    import cv2

    image = cv2.imread(str(written[0]))
    assert image.shape == (512, 960, 3)
    # Identity 0's colour is on the picture; the plain view does not have it.
    color = np.array(identity_bgr(0))
    plain = cv2.imread(str(pizza_scene / "images" / "view_0" / "000000.jpg"))
    count = lambda im: int((np.abs(im.astype(int) - color).sum(-1) < 40).sum())
    assert count(image) > count(plain) + 50


def test_detect_precomputed_keypoints_adds_features(pizza_scene, models_dir, tmp_path):
    kp_dir = tmp_path / "keypoints" / "view_0"
    kp_dir.mkdir(parents=True)
    person = np.zeros((17, 3))
    person[:, :2] = np.linspace([530, 200], [620, 500], 17)
    person[:, 2] = 0.9
    (kp_dir / "000000_keypoints.json").write_text(json.dumps(
        {"people": [{"pose_keypoints_2d": person.ravel().tolist()}]}))
    detect_people.main(pizza_scene, {"models_dir": models_dir, "pose": "precomputed", "cameras": ["view_0"],
                                     "pose_conf": {"path": str(tmp_path / "keypoints")}, "progress": False})
    pf = load_scene(pizza_scene).poses["view_0"][0]
    np.testing.assert_allclose(pf.keypoints[0], person, atol=1e-3)
    assert pf.features.shape == (1, 256)


@pytest.mark.slow
def test_parallel_workers_give_the_serial_result(video_scene, models_dir, tmp_path):
    conf = {"models_dir": models_dir, "max_frames": 1, "progress": False}
    serial = load_scene(detect_people.main(video_scene, {**conf, "workers": 1}).parent)
    detect_people.main(video_scene, {**conf, "workers": 2, "overwrite": True})
    parallel = load_scene(video_scene)
    for cam in VIDEO_SIZES:
        np.testing.assert_allclose(parallel.poses[cam][0].keypoints, serial.poses[cam][0].keypoints, atol=0.01)


# ----------------------------------------------------------------------------- bad input

def test_unopenable_video_is_named_and_leaves_no_poses(tmp_path, models_dir):
    root = tmp_path / "bad"
    (root / "videos").mkdir(parents=True)
    (root / "videos" / "cam01.mp4").write_text("this is not a video")
    write_cameras(root, {"cam01": (640, 480)})
    with pytest.raises(InputError, match=r"cam01\.mp4.*cannot open"):
        detect_people.main(root, {"models_dir": models_dir})
    assert not (root / "poses").exists() and not list(root.glob(".tmp-*"))


def test_unreadable_image_is_named(tmp_path, models_dir):
    root = tmp_path / "bad"
    (root / "images" / "c0").mkdir(parents=True)
    (root / "images" / "c0" / "frame_0001.png").write_bytes(b"\x89PNG broken")
    write_cameras(root, {"c0": (640, 480)})
    with pytest.raises(InputError, match=r"frame_0001\.png.*unreadable"):
        detect_people.main(root, {"models_dir": models_dir})


def test_worker_count_is_one_per_core_at_most_one_per_camera():
    conf = detect_people.merge_conf({})
    cores = os.cpu_count() or 1
    assert [detect_people.local_workers(conf, n) for n in (1, 4)] == [1, min(cores, 4)]
    assert detect_people.local_workers({**conf, "workers": 3}, 2) == 2


def test_an_error_in_one_worker_names_the_file_and_writes_nothing(tmp_path, models_dir):
    # Two cameras on two worker threads; the second camera's second image is broken.
    views = shared_path("data", "panoptic_pizza")
    root = tmp_path / "scene"
    for cam in ("c0", "c1"):
        (root / "images" / cam).mkdir(parents=True)
        for frame in (0, 1):
            os.symlink(views / f"view_{frame}.jpg", root / "images" / cam / f"{frame:06d}.jpg")
    (root / "images" / "c1" / "000001.jpg").unlink()
    (root / "images" / "c1" / "000001.jpg").write_bytes(b"\xff\xd8 broken")
    write_cameras(root, {"c0": (960, 512), "c1": (960, 512)})
    with pytest.raises(InputError, match=r"c1.000001\.jpg.*unreadable"):
        detect_people.main(root, {"models_dir": models_dir, "workers": 2, "progress": False})
    assert not (root / "poses").exists() and not list(root.glob(".tmp-*"))


def test_camera_with_media_but_no_intrinsics(video_scene, models_dir):
    write_cameras(video_scene, {"cam01": VIDEO_SIZES["cam01"]})
    with pytest.raises(InputError, match=r"cameras\.json.*'cam03'"):
        detect_people.main(video_scene, {"models_dir": models_dir})


def test_frame_size_must_match_cameras_json(video_scene, models_dir):
    write_cameras(video_scene, {"cam01": (1920, 1080), "cam03": VIDEO_SIZES["cam03"]})
    with pytest.raises(InputError, match=r"cam01\.mp4.*1080x1920.*1920x1080"):
        detect_people.main(video_scene, {"models_dir": models_dir, "max_frames": 1, "progress": False})
    assert not (video_scene / "poses").exists()


def test_wrong_model_signature(pizza_scene, models_dir):
    with pytest.raises(InputError, match="movenet_lightning_int8w_floatact.onnx.*expected.*got"):
        detect_people.main(pizza_scene, {"models_dir": models_dir,
                                         "detector_conf": {"model": "movenet_lightning_int8w_floatact.onnx"}})
    assert not (pizza_scene / "poses").exists()


def test_unknown_option(pizza_scene):
    with pytest.raises(InputError, match="unknown option.*max_frame"):
        detect_people.main(pizza_scene, {"max_frame": 3})


@pytest.mark.parametrize("frac", [0, 1.5, "x", True])
def test_pose_nms_frac_is_checked(pizza_scene, frac):
    with pytest.raises(InputError, match="pose_nms_frac"):
        detect_people.main(pizza_scene, {"pose_nms_frac": frac})


def test_default_detection_drops_a_repeated_pose(pizza_scene, models_dir):
    """In pizza's view_4 MoveNet puts two boxes' poses on one man; by default one of them is dropped."""
    from pme_sfm import plugins

    conf = {"models_dir": models_dir, "reid": "color_histogram", "progress": False, "cameras": ["view_4"]}
    detect_people.main(pizza_scene, {**conf, "pose_nms_frac": None})
    every_pose = load_scene(pizza_scene).poses["view_4"][0].keypoints
    detect_people.main(pizza_scene, {**conf, "overwrite": True})
    kept = load_scene(pizza_scene).poses["view_4"][0].keypoints
    assert len(kept) == len(every_pose) - 1
    repeated = plugins.duplicate_poses(every_pose, detect_people.default_conf["pose_nms_frac"])
    assert repeated.sum() == 1
    np.testing.assert_allclose(kept, every_pose[~repeated])


@pytest.mark.slow
def test_different_frame_counts_warn_and_align_by_index(pizza_scene, models_dir, caplog):
    views = shared_path("data", "panoptic_pizza")
    os.symlink(views / "view_1.jpg", pizza_scene / "images" / "view_0" / "000001.jpg")
    with caplog.at_level(logging.WARNING):
        detect_people.main(pizza_scene, {"models_dir": models_dir, "progress": False,
                                         "reid": "color_histogram"})
    assert "different frame counts" in caplog.text and "aligned by index" in caplog.text
    scene = load_scene(pizza_scene)
    assert sorted(scene.poses["view_0"]) == [0, 1] and sorted(scene.poses["view_1"]) == [0]


def test_media_frame_index_and_every(tmp_path):
    import cv2

    folder = tmp_path / "seq"
    folder.mkdir()
    for f in (3, 10, 7, 12):
        cv2.imwrite(str(folder / f"cam2_img{f:04d}.png"), np.full((8, 6, 3), f, np.uint8))
    media = open_media(folder)
    info = media.info()
    assert (info.num_frames, info.width, info.height, info.fps) == (4, 6, 8, None)
    assert [f for f, _ in media.frames()] == [3, 7, 10, 12]
    assert [(f, int(im[0, 0, 0])) for f, im in media.frames(every=2)] == [(3, 3), (10, 10)]
    assert [f for f, _ in media.frames(max_frames=2)] == [3, 7]


def test_video_frames_decoded_in_order():
    video = shared_path("data", "pose2sim_single", "videos", "cam01.mp4")
    media = open_media(video)
    info = media.info()
    assert (info.num_frames, info.fps, info.width, info.height) == (100, 60.0, 1080, 1920)
    frames = list(media.frames(every=40))
    assert [f for f, _ in frames] == [0, 40, 80]
    assert frames[0][1].shape == (1920, 1080, 3)


# ----------------------------------------------------------------------------- CLI

def _run_cli(argv):
    from pme_sfm import cli

    try:
        return cli.main(argv)
    except ModuleNotFoundError as e:  # the CLI imports every stage; others may not exist yet
        if e.name and e.name.startswith("pme_sfm") and not e.name.startswith("pme_sfm.detect"):
            pytest.skip(f"pme_sfm.cli cannot build its parser: stage module {e.name} is missing")
        raise


def test_cli_detect_and_help(pizza_scene, models_dir, capsys):
    with pytest.raises(SystemExit) as e:
        _run_cli(["detect", "--help"])
    assert e.value.code == 0
    assert "--models-dir" in capsys.readouterr().out
    assert _run_cli(["detect", str(pizza_scene), "--models-dir", str(models_dir), "--cameras", "view_2",
                     "--reid", "color_histogram", "--detector-conf", "score_threshold=0.5",
                     "--no-progress"]) == 0
    assert len(load_scene(pizza_scene).poses["view_2"][0]) >= 3
    # Bad input: exit code 2, no traceback.
    assert _run_cli(["detect", str(pizza_scene), "--models-dir", str(pizza_scene), "--overwrite"]) == 2


def test_stage_arguments_become_a_config(pizza_scene, models_dir):
    parser = argparse.ArgumentParser()
    detect_people.add_arguments(parser)
    args = parser.parse_args([str(pizza_scene), "--models-dir", str(models_dir), "--cameras", "view_4",
                              "--reid", "reid_onnx", "--pose-conf", "crop_scale=1.3", "--no-progress"])
    assert detect_people.cli(args) == 0
    assert load_scene(pizza_scene).poses["view_4"][0].features.shape[1] == 256
    args = parser.parse_args([str(pizza_scene), "--detector-conf", "oops", "--overwrite"])
    with pytest.raises(InputError, match="--detector-conf.*KEY=VALUE"):
        detect_people.cli(args)


# ----------------------------------------------------------------------------- the real chain

@pytest.mark.slow
def test_real_pizza_images_to_cameras_and_overlays(models_dir, tmp_path):
    """convert pizza -> `run` (detect with the real re-ID, match, reconstruct, overlays) -> the
    cameras agree with the Panoptic calibration and every view has its overlay."""
    import cv2

    from pme_sfm import pipeline
    from pme_sfm.datasets.convert import main as convert
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.scene import read_gt, read_identities

    scene = convert("pizza", shared_path("data", "panoptic_pizza"), tmp_path / "scene")
    gt = read_gt(scene).cam_from_world
    # the defaults, as `pme-sfm run` uses them: the pair thresholds adapt to one instant's few joints
    out = pipeline.main(scene, tmp_path / "out", {"detect": {"models_dir": str(models_dir), "progress": False}})

    features = json.loads((scene / "poses" / "view_0" / "000000.json").read_text())["people"][0]["feature"]
    assert len(features) == 256  # the real re-ID model, not the colour-histogram fallback
    matching = json.loads((out / "matching.json").read_text())
    assert matching["num_people"] == 4  # K from the per-camera counts of the one frame
    ids = read_identities(out / "identities.jsonl")
    assert all(len(np.unique(v[v >= 0])) == (v >= 0).sum() for v in ids.values())  # one id per view
    assert len({int(i) for v in ids.values() for i in v if i >= 0}) == 4

    figures = evaluate(scene, out)
    assert figures["registered"] == "5/5", figures
    assert figures["rotation_deg_max"] < 12 and figures["position_rel_max"] < 0.12, figures

    for cam in gt:
        image = cv2.imread(str(out / "overlays" / f"{cam}_000000.jpg"))
        assert image is not None and image.shape == (512, 960, 3)
        # drawn people: saturated colour pixels the photo of a grey dome hardly has
        hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
        photo = cv2.cvtColor(cv2.imread(str(scene / "images" / cam / "000000.jpg")), cv2.COLOR_BGR2HSV)
        assert (hsv[..., 1] > 200).sum() > (photo[..., 1] > 200).sum() + 500
