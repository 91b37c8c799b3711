"""`pme-sfm run` and `pme-sfm demo` end to end on small synthetic scenes."""
from __future__ import annotations

import json

import pycolmap
import pytest

from pme_sfm.cli import main


@pytest.fixture(scope="module")
def run_out(synth_scene, tmp_path_factory):
    scene = synth_scene("default", num_frames=40)
    out = tmp_path_factory.mktemp("run") / "out"
    assert main(["-q", "run", str(scene), "-o", str(out)]) == 0
    return scene, out


@pytest.mark.slow
def test_run_writes_every_output(run_out):
    _, out = run_out
    for name in ("identities.jsonl", "matching.json", "database.db", "keypoints_index.npz",
                 "skeletons.jsonl", "joints.ply", "cameras.ply", "rig.json", "cameras.toml", "report.json"):
        assert (out / name).is_file(), name
    assert list((out / "trc").glob("person_*.trc"))
    report = json.loads((out / "report.json").read_text())
    assert len(report["cameras_registered"]) == 5
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert {img.name for img in rec.images.values()} == {f"cam{i}" for i in range(5)}
    assert json.loads((out / "matching.json").read_text())["cues"] == ["appearance", "geometry"]


@pytest.mark.slow
def test_run_skips_finished_stages(run_out, caplog):
    scene, out = run_out
    before = (out / "report.json").stat().st_mtime_ns
    with caplog.at_level("INFO"):
        assert main(["run", str(scene), "-o", str(out)]) == 0
    assert (out / "report.json").stat().st_mtime_ns == before
    assert "exists, skipped" in caplog.text


@pytest.mark.slow
def test_demo_prints_the_figures(tmp_path, capsys):
    assert main(["-q", "demo", "-o", str(tmp_path / "demo"), "--frames", "30"]) == 0
    out = capsys.readouterr().out
    assert "| demo | 5/5 |" in out
    assert (tmp_path / "demo" / "result" / "skeletons.jsonl").is_file()


@pytest.mark.slow
def test_run_takes_stage_options_from_a_config_file(synth_scene, tmp_path):
    scene = synth_scene("easy", num_frames=20)
    config = tmp_path / "run.json"
    config.write_text(json.dumps({"match": {"track_length": 5}, "reconstruct": {"joint_noise_px": 2.0}}))
    out = tmp_path / "out"
    assert main(["-q", "run", str(scene), "-o", str(out), "--config", str(config)]) == 0
    assert json.loads((out / "matching.json").read_text())["options"]["track_length"] == 5
    config.write_text(json.dumps({"mtch": {}}))
    assert main(["-q", "run", str(scene), "-o", str(tmp_path / "out2"), "--config", str(config)]) == 2
    config.write_text(json.dumps({"match": {"no_such_option": 1}}))
    assert main(["-q", "run", str(scene), "-o", str(tmp_path / "out3"), "--config", str(config)]) == 2


def test_failed_run_leaves_no_output_folder(tmp_path):
    scene = tmp_path / "scene"
    (scene / "poses").mkdir(parents=True)
    (scene / "cameras.json").write_text(json.dumps({"cameras": {"a": {
        "model": "PINHOLE", "width": 10, "height": 10, "params": [1, 1, 5, 5]}}}))
    assert main(["-q", "run", str(scene), "-o", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_run_scale_flags_reach_the_reconstruction(synth_scene, tmp_path):
    scene = synth_scene("easy", num_frames=20)
    out = tmp_path / "out"
    assert main(["-q", "run", str(scene), "-o", str(out), "--stature-m", "1.6", "--world-frame", "floor",
                 "--fps", "60"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["scale"]["method"] == "stature_from_legs" and report["scale"]["stature_m"] == 1.6
    assert report["frame"]["world_frame"] == "floor"
    assert report["trc"]["fps"] == 60.0 and report["trc"]["axes"].startswith("y up")
    assert "60\t60\t" in next((out / "trc").glob("person_*.trc")).read_text().splitlines()[2]
    assert main(["-q", "run", str(scene), "-o", str(out), "--overwrite",
                 "--camera-distance", "cam0", "cam1", "4.0"]) == 0
    assert json.loads((out / "report.json").read_text())["scale"]["method"] == "camera_distance"
    assert main(["-q", "run", str(scene), "-o", str(tmp_path / "bad"),
                 "--camera-distance", "cam0", "cam1", "far"]) == 2
    assert not (tmp_path / "bad").exists()
    # a bad reconstruction option stops the run before matching writes anything
    assert main(["-q", "run", str(scene), "-o", str(tmp_path / "bad"), "--fps", "-5"]) == 2
    assert not (tmp_path / "bad").exists()
