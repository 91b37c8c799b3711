"""Unknown intrinsics (pme_sfm.reconstruction.intrinsics) and scenes from videos (pme-sfm init)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from pme_sfm.errors import InputError
from conftest import shared_path


def _withheld(scene, tmp_path, mode):
    """A copy of ``scene`` whose cameras.json lacks the params (unknown) or has focals 10% off (refine)."""
    cams = json.loads((scene / "cameras.json").read_text())["cameras"]
    if mode == "unknown":
        cams = {n: {k: v for k, v in c.items() if k != "params"} for n, c in cams.items()}
    else:
        cams = {n: {**c, "params": [p * 1.1 if i < 2 else p for i, p in enumerate(c["params"])]}
                for n, c in cams.items()}
    out = tmp_path / f"withheld_{mode}"
    out.mkdir()
    (out / "cameras.json").write_text(json.dumps({"cameras": cams}))
    for sub in ("poses", "gt"):
        os.symlink(scene / sub, out / sub)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("mode, tolerance", [("refine", 0.01), ("unknown", 0.03)])
def test_focal_recovered(synth_scene, tmp_path, mode, tolerance):
    from pme_sfm import pipeline

    scene = synth_scene("easy", num_frames=100)
    truth = json.loads((scene / "cameras.json").read_text())["cameras"]
    out = pipeline.main(_withheld(scene, tmp_path, mode), tmp_path / "out",
                        {"overwrite": True, "overlays": False, "intrinsics": {"mode": mode}})
    report = json.loads((out / "report.json").read_text())
    assert len(report["cameras_registered"]) == len(truth)
    for name, entry in report["intrinsics"]["cameras"].items():
        for i in (0, 1):  # fx and fy (unknown: one focal length, square pixels)
            f_true, f_est = truth[name]["params"][i], entry["estimated_params"][i]
            assert abs(f_est / f_true - 1) < tolerance, (name, i, f_est, f_true)
        assert entry["sensitivity"]["focal_std_rel"] > 0
    # the exports and the model carry the estimate
    from pme_sfm.scene.init_scene import read_intrinsics
    from pme_sfm.reconstruction.intrinsics import model_cameras
    from pme_sfm.scene import read_cameras

    exported = read_intrinsics(out / "cameras.toml")
    in_model = model_cameras(out / "sparse" / "0", read_cameras(scene / "cameras.json"))
    for name, entry in report["intrinsics"]["cameras"].items():
        assert exported[name]["K"][0, 0] == pytest.approx(entry["estimated_params"][0], rel=1e-4)
        assert in_model[name].params[0] == pytest.approx(entry["estimated_params"][0], rel=1e-4)


def test_unknown_with_params_is_an_error(synth_scene, tmp_path):
    from pme_sfm.reconstruction import intrinsics

    scene = synth_scene("easy", num_frames=20)
    with pytest.raises(InputError, match="use --intrinsics refine") as e:
        intrinsics.initial_cameras(scene / "cameras.json", intrinsics.check_conf({"mode": "unknown"}))
    assert "cameras.json" in str(e.value)


def test_unknown_starts_at_the_centre(tmp_path):
    from pme_sfm.reconstruction import intrinsics

    path = tmp_path / "cameras.json"
    path.write_text(json.dumps({"cameras": {"a": {"model": "OPENCV", "width": 1000, "height": 500}}}))
    cam = intrinsics.initial_cameras(path, intrinsics.check_conf({"mode": "unknown"}))["a"]
    np.testing.assert_allclose(cam.params, [1200, 1200, 499.5, 249.5, 0, 0, 0, 0])


def test_init_writes_cameras_from_a_real_video(tmp_path):
    from pme_sfm.cli import main
    from pme_sfm.scene import find_media

    video = shared_path("data", "pose2sim_single", "videos", "cam01.mp4")
    assert main(["init", str(tmp_path / "scene"), str(video)]) == 0
    cams = json.loads((tmp_path / "scene" / "cameras.json").read_text())["cameras"]
    assert cams == {"cam01": {"model": "PINHOLE", "width": 1080, "height": 1920, "fps": 60.0}}
    link = find_media(tmp_path / "scene", "cam01")
    assert link.is_symlink() and link.resolve() == video.resolve()


def test_init_imports_intrinsics_from_toml(tmp_path):
    from pme_sfm.scene.init_scene import main, read_intrinsics

    video = shared_path("data", "pose2sim_single", "videos", "cam01.mp4")
    toml = tmp_path / "calib.toml"
    toml.write_text('[cam_1]\nname = "cam01"\nsize = [ 1080.0, 1920.0,]\n'
                    'matrix = [ [ 1500.0, 0.0, 540.0,], [ 0.0, 1501.0, 960.0,], [ 0.0, 0.0, 1.0,],]\n'
                    'distortions = [ 0.01, -0.02, 0.0, 0.0,]\nrotation = [0, 0, 0]\ntranslation = [0, 0, 0]\n'
                    '[metadata]\nadjusted = false\n')
    assert set(read_intrinsics(toml)) == {"cam01"}
    main(tmp_path / "scene", [video], {"intrinsics_from": str(toml), "media": "copy"})
    cam = json.loads((tmp_path / "scene" / "cameras.json").read_text())["cameras"]["cam01"]
    assert cam["model"] == "OPENCV" and cam["params"] == [1500.0, 1501.0, 540.0, 960.0, 0.01, -0.02, 0.0, 0.0]
    assert not (tmp_path / "scene" / "videos" / "cam01.mp4").is_symlink()
    bad = tmp_path / "bad.toml"
    bad.write_text("[cam_1\nname=")
    with pytest.raises(InputError, match="bad.toml"):
        read_intrinsics(bad)


def test_init_rejects_what_is_not_a_video(tmp_path):
    from pme_sfm.scene.init_scene import main

    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="notes.txt: not a video"):
        main(tmp_path / "scene", [tmp_path / "notes.txt"])


@pytest.mark.slow
def test_rigid_bones_find_a_focal_error_shared_by_all_cameras(synth_scene, tmp_path):
    """All focal lengths 15% too long (what reprojection alone gave on the Pose2Sim videos): the
    people's bones are most rigid at 1 / 1.15 of them, and the report's warning says by how much
    the two cues disagree."""
    from pme_sfm import pipeline
    from pme_sfm.reconstruction import intrinsics
    import pycolmap

    scene = synth_scene("easy", num_frames=60)
    out = pipeline.main(scene, tmp_path / "out", {"overwrite": True, "overlays": False})
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    for cam in rec.cameras.values():
        params = np.array(cam.params)
        params[list(cam.focal_length_idxs())] *= 1.15
        cam.params = params
    wrong = tmp_path / "wrong_focal"
    wrong.mkdir()
    rec.write(str(wrong))
    conf = intrinsics.check_conf({"mode": "unknown"})
    rigid = intrinsics.rigidity_scale(wrong, intrinsics.model_keys(out), tuple(conf["rigidity_scale_range"]),
                                      conf["probe_rel"])
    assert rigid["scale"] == pytest.approx(1 / 1.15, rel=0.02)
    # rigidity at 1 (the wrong focals) is clearly worse than at the scale found
    at_1 = next(r for s, r, _ in rigid["curve"] if s == 1.0)
    assert at_1 > 1.2 * min(r for _, r, _ in rigid["curve"])
    rigid.update(rigidity_at_1=at_1, rigidity=min(r for _, r, _ in rigid["curve"]))
    warnings = intrinsics.focal_warnings({}, 0.001, rigid, conf)
    assert len(warnings) == 1 and "disagree" in warnings[0]
    assert f"{100 * (rigid['scale'] - 1):+.1f}%" in warnings[0]
    # and no warning when the cues agree and the focals are pinned
    assert intrinsics.focal_warnings({"a": {"focal_std_rel": 0.001}}, 0.001, {**rigid, "scale": 1.005}, conf) == []


def test_in_model_keeps_focal_centre_and_distortion():
    from pme_sfm.reconstruction.intrinsics import in_model
    from pme_sfm.scene import Camera

    simple = Camera("a", "SIMPLE_RADIAL", 1000, 500, np.array([900.0, 499.5, 249.5, 0.01]))
    np.testing.assert_allclose(in_model(simple, "OPENCV").params, [900, 900, 499.5, 249.5, 0.01, 0, 0, 0])
    opencv = Camera("a", "OPENCV", 1000, 500, np.array([900.0, 910.0, 490, 250, 0.02, 0.001, 0, 0]))
    np.testing.assert_allclose(in_model(opencv, "SIMPLE_RADIAL").params, [905, 490, 250, 0.02])
    assert in_model(opencv, "OPENCV") is opencv


def test_a_focal_length_out_of_bounds_is_a_reconstruction_error():
    from pme_sfm.errors import ReconstructionError
    from pme_sfm.reconstruction.intrinsics import check_focals
    from pme_sfm.scene import Camera

    good = Camera("good", "SIMPLE_PINHOLE", 1000, 500, np.array([1200.0, 499.5, 249.5]))
    check_focals({"good": good})
    drifted = Camera("cam02", "SIMPLE_PINHOLE", 1000, 500, np.array([8.6e5, 499.5, 249.5]))
    with pytest.raises(ReconstructionError, match="cam02 \\(f = 860000 px\\).*--intrinsics refine"):
        check_focals({"good": good, "cam02": drifted})


@pytest.mark.slow
def test_square_pixels_undo_a_common_aspect_error(tmp_path):
    """Every fy 3% short (what pass 1 gave on the synthetic default scene, fx right): one focal
    length per camera and pycolmap's BA bring them back towards the truth (real BA, synthetic scene)."""
    from pme_sfm import pipeline
    from pme_sfm.reconstruction import intrinsics
    import pycolmap

    from pme_sfm.synth.synthesize import main as synthesize

    scene = synthesize(tmp_path / "scene", preset="easy", overrides={"num_frames": 60, "camera_models": ["PINHOLE"]})
    truth = json.loads((scene / "cameras.json").read_text())["cameras"]
    out = pipeline.main(scene, tmp_path / "out", {"overwrite": True, "overlays": False})
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    for cam in rec.cameras.values():
        params = np.array(cam.params)
        params[list(cam.focal_length_idxs())[1:]] *= 0.97
        cam.params = params
    (tmp_path / "aspect_off").mkdir()
    rec.write(str(tmp_path / "aspect_off"))
    square = pycolmap.Reconstruction(str(intrinsics.square_pixel_model(tmp_path / "aspect_off", tmp_path / "square")))
    errors = []
    for image in square.images.values():
        cam = square.cameras[image.camera_id]
        assert cam.model.name == "SIMPLE_PINHOLE"
        errors.append(cam.params[0] / truth[image.name]["params"][0] - 1)
    # from sqrt(fx fy) = 1.5% short: seen +0.19, -0.09, +0.15, -1.13%
    assert max(abs(e) for e in errors) < 0.014 and abs(np.median(errors)) < 0.005, errors
