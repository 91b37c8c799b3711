"""Time offsets between unsynchronised cameras (pme_sfm.sync.timesync, pme_sfm.sync.synchronize, synth clocks)."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from pme_sfm.sync import synchronize
from pme_sfm.sync import timesync
from pme_sfm.errors import InputError
from pme_sfm.scene import PoseFrame, load_scene, read_gt, write_scene

OFFSETS_S = [0.0, 0.4, -0.72, 1.1]   # 12, -21.6 and 33 frames at 30 fps


@pytest.fixture(scope="module")
def unsynced(tmp_path_factory):
    from pme_sfm.synth.synthesize import main as synthesize

    out = tmp_path_factory.mktemp("unsynced") / "scene"
    return synthesize(out, preset="easy", overrides={"num_frames": 150, "fps": 30.0,
                                                     "camera_time_offsets_s": OFFSETS_S})


def test_synth_writes_clocks_to_gt_and_cameras(unsynced):
    gt = read_gt(unsynced)
    assert gt.info["time"]["offset_frames"] == {"cam0": 0.0, "cam1": 12.0, "cam2": -21.6, "cam3": 33.0}
    cams = json.loads((unsynced / "cameras.json").read_text())["cameras"]
    assert all(c["fps"] == 30.0 for c in cams.values())
    assert sorted(gt.joints3d) == list(range(150))   # GT on the reference timeline


def test_synth_frame_rates(tmp_path):
    from pme_sfm.synth.synthesize import main as synthesize

    out = synthesize(tmp_path / "s", preset="easy",
                     overrides={"num_frames": 30, "fps": 30.0, "camera_fps": [30, 60, 30, 60]})
    scene = load_scene(out)
    assert [len(scene.poses[c]) for c in scene.camera_names] == [30, 60, 30, 60]
    with pytest.raises(InputError, match="first camera is the reference"):
        synthesize(tmp_path / "t", preset="easy", overrides={"camera_time_offsets_s": [1, 0, 0, 0]})


@pytest.mark.slow
def test_auto_recovers_synthetic_offsets(unsynced, tmp_path):
    synced = synchronize.main(unsynced, tmp_path, {"sync": "auto", "estimate": {"max_offset_s": 1.2}})
    report = json.loads((tmp_path / "sync.json").read_text())
    truth = read_gt(unsynced).info["time"]["offset_frames"]
    for cam, entry in report["cameras"].items():
        assert entry["offset_frames_integer"] == round(truth[cam]), cam
        assert abs(entry["offset_frames"] - truth[cam]) < 0.25, cam
        assert entry["offset_s"] == pytest.approx(entry["offset_frames"] / 30.0, abs=1e-5)
    assert (tmp_path / "sync.png").stat().st_size > 1000
    assert set(report["cameras"]["cam1"]["evidence"]) == {"offsets_frames", "score"}
    # the resampled view: cam3's frame 0 is reference frame 33; SCENE is left as it was
    original, view = load_scene(unsynced), load_scene(synced)
    assert (synced / "gt").is_symlink()
    assert sorted(original.poses["cam1"]) == list(range(150))
    assert min(view.poses["cam3"]) == 33 and max(view.poses["cam3"]) == 149
    assert min(view.poses["cam2"]) == 0 and max(view.poses["cam2"]) <= 149 - 21


@pytest.mark.slow
def test_file_offsets_are_applied(unsynced, tmp_path):
    path = tmp_path / "offsets.json"
    path.write_text(json.dumps({"cam1": 12, "cam2": -22, "cam3": 33}))
    synced = synchronize.main(unsynced, tmp_path / "out", {"sync": str(path)})
    original, view = load_scene(unsynced), load_scene(synced)
    f = 40
    # camera frame f shows reference frame f + offset
    np.testing.assert_array_equal(view.poses["cam1"][f].keypoints, original.poses["cam1"][f - 12].keypoints)
    np.testing.assert_array_equal(view.poses["cam2"][f].keypoints, original.poses["cam2"][f + 22].keypoints)
    report = json.loads((tmp_path / "out" / "sync.json").read_text())
    assert report["method"].startswith("file") and report["cameras"]["cam3"]["offset_frames"] == 33


@pytest.mark.parametrize("content, message", [
    ({"cam9": 3}, "unknown camera"),
    ({"cam1": "three"}, "must be numbers"),
    ({"cam1": True}, "must be numbers"),
    ([1, 2], "expected an object"),
])
def test_bad_offsets_file_names_the_file(unsynced, tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    with pytest.raises(InputError, match=message) as e:
        synchronize.main(unsynced, tmp_path / "out", {"sync": str(path)})
    assert str(path) in str(e.value)
    assert not (tmp_path / "out" / "sync.json").exists()


def test_no_motion_falls_back_to_none_with_a_warning(tmp_path, caplog):
    from pme_sfm.scene import Camera

    cams = {c: Camera(c, "PINHOLE", 640, 480, [500, 500, 320, 240]) for c in ("a", "b")}
    rng = np.random.default_rng(0)
    still = np.concatenate([rng.uniform(100, 400, (1, 17, 2)), np.ones((1, 17, 1))], -1)
    poses = {c: {f: PoseFrame(still.copy()) for f in range(60)} for c in cams}
    scene = write_scene(tmp_path / "still", cams, poses)
    with caplog.at_level(logging.WARNING):
        synchronize.main(scene, tmp_path / "out", {"sync": "auto"})
    report = json.loads((tmp_path / "out" / "sync.json").read_text())
    assert report["method"].startswith("none")
    assert all(e["offset_frames"] == 0 for e in report["cameras"].values())
    assert "no usable motion" in caplog.text and "falling back" in caplog.text


def test_subframe_resampling_interpolates_tracked_people():
    from pme_sfm.scene import Camera

    cam = Camera("a", "PINHOLE", 640, 480, [500, 500, 320, 240])
    frames = {}
    for f in range(10):
        kp = np.zeros((1, 17, 3))
        kp[0, :, 0] = 100 + 10 * f + np.arange(17)
        kp[0, :, 1] = 200 + np.arange(17)
        kp[0, :, 2] = 0.9
        frames[f] = PoseFrame(kp)
    out = timesync.resample_poses(cam, frames, 2.5, 30.0, 30.0, range(0, 8))
    # camera frame f shows reference frame f + 2.5: reference frame 3 is camera frame 0.5
    np.testing.assert_allclose(out[3].keypoints[0, 0, 0], 105.0)
    np.testing.assert_allclose(out[7].keypoints[0, 5, :2], [145.0 + 5, 205.0])


def test_run_with_sync_none_is_todays_behaviour(unsynced, tmp_path):
    from pme_sfm import pipeline

    assert pipeline.default_conf["sync"] == {"sync": "none"}
    scene, seconds = synchronize.run_step(unsynced, tmp_path, pipeline.default_conf["sync"], True)
    assert scene == unsynced and seconds is None and not (tmp_path / "sync.json").exists()


def test_sync_cli(unsynced, tmp_path):
    from pme_sfm.cli import main

    path = tmp_path / "o.json"
    path.write_text(json.dumps({"cam1": 12}))
    assert main(["sync", str(unsynced), "-o", str(tmp_path / "out"), "--sync", str(path)]) == 0
    assert main(["sync", str(unsynced), "-o", str(tmp_path / "out2"), "--sync", str(tmp_path / "nope.json")]) == 2


@pytest.mark.slow
def test_run_with_sync_file_reconstructs_and_reports(unsynced, tmp_path):
    from pme_sfm.cli import main

    path = tmp_path / "offsets.json"
    path.write_text(json.dumps(read_gt(unsynced).info["time"]["offset_frames"]))
    out = tmp_path / "out"
    assert main(["run", str(unsynced), "-o", str(out), "--sync", str(path)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert len(report["cameras_registered"]) == 4
    assert report["sync"]["cameras"]["cam3"]["offset_frames"] == 33.0
    assert report["sync"]["method"].startswith("file")
    assert (out / "synced" / "poses").is_dir() and (out / "sync.png").is_file()
