"""End-to-end tests of `pme-sfm reconstruct` on small synthetic scenes with ground truth."""
from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pme_sfm import atomic, skeleton
from pme_sfm.errors import InputError
from pme_sfm.evaluation.ground_truth import read_cam_from_world
from pme_sfm.evaluation.metrics import camera_errors, mpjpe
from pme_sfm.reconstruction import reconstruct
from pme_sfm.export import outputs
from pme_sfm.scene import Scene, load_scene, read_gt, read_identities, read_skeletons, write_identities

NUM_FRAMES = 40


@pytest.fixture(scope="module")
def scene(synth_scene):
    return synth_scene("default", num_frames=NUM_FRAMES)


@pytest.fixture(scope="module")
def gt(scene):
    return read_gt(scene)


@pytest.fixture(scope="module")
def out(scene, tmp_path_factory):
    """One reconstruction of the small scene with the default options (GT identities)."""
    out = tmp_path_factory.mktemp("rec") / "out"
    return reconstruct.main(scene, scene / "gt" / "identities.jsonl", out)


def aligned_mpjpe(out: Path, gt, errors) -> float:
    sim = errors["similarity"]
    skel = read_skeletons(out / "skeletons.jsonl")
    pred, truth = [], []
    for f, people in skel.items():
        for pid, joints in people.items():  # GT identities: person ids are the GT ids
            pred.append(sim.apply(joints))
            truth.append(gt.joints3d[f][pid])
    return mpjpe(np.stack(pred), np.stack(truth))


@pytest.mark.slow
def test_all_cameras_registered_and_accurate(out, gt):
    report = json.loads((out / "report.json").read_text())
    assert report["cameras_registered"] == sorted(gt.cam_from_world)
    assert report["cameras_not_registered"] == {}
    runs = report["mapper_runs"]  # one run when it is complete and large, else two that agree; the largest kept
    assert max(r["registered"] for r in runs) == len(gt.cam_from_world)
    assert len(runs) >= 2 or runs[0]["observations"] >= reconstruct.default_conf["single_run_min_observations"]
    assert all(r["agrees_with_pairs"] and r["two_view_rotation_deg"] < 10 for r in runs)
    kept = max(runs, key=lambda r: (r["agrees_with_pairs"], r["registered"], r["observations"]))
    assert report["mapper_run_kept"] == kept["seed"]
    err = camera_errors(read_cam_from_world(out), gt.cam_from_world)
    assert err["missing"] == []
    assert err["rotation_deg_max"] < 0.3
    assert err["position_rel_max"] < 0.01
    assert aligned_mpjpe(out, gt, err) < 0.025


@pytest.mark.slow
def test_metric_scale_makes_the_median_person_the_default_stature(out):
    from pme_sfm.reconstruction.reconstruct import default_conf
    from pme_sfm.reconstruction.scale import person_statures

    statures = person_statures(read_skeletons(out / "skeletons.jsonl"))
    assert len(statures) >= 2
    # measured on the final (interpolated, filtered) skeletons, so close to but not exactly the prior
    assert np.median(list(statures.values())) == pytest.approx(default_conf["stature_m"], rel=0.02)
    report = json.loads((out / "report.json").read_text())
    assert report["scale"]["method"] == "stature_from_legs"


@pytest.mark.slow
def test_metric_scale_from_camera_distance(scene, gt, tmp_path):
    (Ra, ta), (Rb, tb) = gt.cam_from_world["cam0"], gt.cam_from_world["cam2"]
    d = float(np.linalg.norm(-Ra.T @ ta + Rb.T @ tb))
    out = reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out",
                           {"camera_distance": ["cam0", "cam2", d], "origin_camera": "cam1"})
    err = camera_errors(read_cam_from_world(out), gt.cam_from_world)
    assert err["scale_error_rel"] < 0.01
    R1, t1 = read_cam_from_world(out)["cam1"]
    np.testing.assert_allclose(R1, np.eye(3), atol=1e-9)  # the origin camera is the world frame
    np.testing.assert_allclose(t1, 0, atol=1e-9)


@pytest.mark.slow
def test_floor_world_frame(scene, gt, tmp_path):
    out = reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out",
                           {"world_frame": "floor", "ankle_height_m": 0.0})
    err = camera_errors(read_cam_from_world(out), gt.cam_from_world)
    # the synthetic world is z up with the floor at z = 0: est up must map onto GT up
    up_in_gt = err["similarity"].R @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(up_in_gt[2])) < 3.0
    skel = read_skeletons(out / "skeletons.jsonl")
    ankles_est = np.array([j[list(skeleton.ANKLES), 2] for p in skel.values() for j in p.values()]).ravel()
    ankles_gt = np.array([j[list(skeleton.ANKLES), 2] for p in gt.joints3d.values() for j in p.values()]).ravel()
    assert np.nanpercentile(ankles_est, 10) == pytest.approx(0.0, abs=0.01)  # the floor is z = 0
    assert abs(np.nanmedian(ankles_est) - (np.nanmedian(ankles_gt) - np.nanpercentile(ankles_gt, 10))) < 0.03
    # the TRC files are y up (OpenSim): their y is the floor frame's z, their z its -y
    pid = min(skel[min(skel)])
    _, points = read_trc(out / "trc" / f"person_{pid}.trc")
    first = min(f for f, people in skel.items() if pid in people)
    np.testing.assert_allclose(points[0][:17], skel[first][pid] @ outputs.YUP_FROM_ZUP.T, atol=1e-5)
    np.testing.assert_allclose(points[0][:17, 1], skel[first][pid][:, 2], atol=1e-5)


@pytest.mark.slow
def test_outputs_are_readable(out, scene, gt):
    import pycolmap
    import trimesh

    poses = read_cam_from_world(out)
    report = json.loads((out / "report.json").read_text())
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_points3D() == report["num_points3D"] > 0
    # rig.json round-trips through COLMAP's reader and encodes cam_from_rig = cam_from_world * world_from_ref
    rigs = pycolmap.read_rig_config(out / "rig.json")
    assert len(rigs) == 1 and len(rigs[0].cameras) == len(poses)
    ref = report["frame"]["origin_camera"]
    for rc in rigs[0].cameras:
        name = rc.image_prefix.rstrip("/")
        if name == ref:
            assert rc.ref_sensor
            continue
        R_rel = poses[name][0] @ poses[ref][0].T
        np.testing.assert_allclose(rc.cam_from_rig.rotation.matrix(), R_rel, atol=1e-6)
        np.testing.assert_allclose(rc.cam_from_rig.translation, poses[name][1] - R_rel @ poses[ref][1], atol=1e-6)
    # cameras.toml: aniposelib / Pose2Sim layout
    import cv2

    calib = tomllib.loads((out / "cameras.toml").read_text())
    sections = [k for k in calib if k.startswith("cam_")]
    assert len(sections) == len(poses) and "metadata" in calib
    cameras = load_scene(scene).cameras
    for key in sections:
        c = calib[key]
        R, _ = cv2.Rodrigues(np.array(c["rotation"]))
        np.testing.assert_allclose(R, poses[c["name"]][0], atol=1e-6)
        np.testing.assert_allclose(c["translation"], poses[c["name"]][1], atol=1e-6)
        np.testing.assert_allclose(c["matrix"], cameras[c["name"]].K)
        assert c["size"] == [cameras[c["name"]].width, cameras[c["name"]].height]
    # PLYs
    joints = trimesh.load(out / "joints.ply")
    skel = read_skeletons(out / "skeletons.jsonl")
    n_joints = sum(int(np.isfinite(j).all(1).sum()) for p in skel.values() for j in p.values())
    assert len(joints.vertices) == n_joints
    frusta = trimesh.load(out / "cameras.ply")
    assert len(frusta.faces) == 6 * len(poses)
    centres = {n: -R.T @ t for n, (R, t) in poses.items()}
    for c in centres.values():
        assert np.min(np.linalg.norm(frusta.vertices - c, axis=1)) < 1e-4
    # skeletons: COCO-17, every GT frame present
    assert set(skel) == set(gt.joints3d)
    assert all(j.shape == (17, 3) for p in skel.values() for j in p.values())


def read_trc(path: Path) -> tuple[dict, np.ndarray]:
    """A TRC file through an independent reader (trc-data-reader) -> (header, [F x M x 3])."""
    from trc import TRCData

    data = TRCData()
    data.load(str(path))
    points = np.array([data[f][1] for f in data["Frame#"]], float)
    return data, points


@pytest.mark.slow
def test_trc_files_hold_every_person_frame_by_frame(out):
    """trc/person_<id>.trc: OpenSim markers read back by another reader equal skeletons.jsonl."""
    skel = read_skeletons(out / "skeletons.jsonl")
    ids = sorted({p for people in skel.values() for p in people})
    assert sorted(p.name for p in (out / "trc").iterdir()) == sorted(f"person_{p}.trc" for p in ids)
    report = json.loads((out / "report.json").read_text())
    assert report["trc"]["fps"] == 30.0 and report["trc"]["fps_source"].startswith("default")
    for pid in ids:
        header, points = read_trc(out / "trc" / f"person_{pid}.trc")
        frames = sorted(f for f, people in skel.items() if pid in people)
        assert header["Markers"] == list(outputs.TRC_MARKERS) and header["Units"] == "m"
        assert float(header["DataRate"]) == 30.0
        assert header["NumFrames"] == len(points) == frames[-1] - frames[0] + 1
        assert header["Frame#"][0] == frames[0] + 1                    # TRC frames count from 1
        np.testing.assert_allclose(header["Time"], (np.array(header["Frame#"]) - 1) / 30.0, atol=1e-6)
        for k, f in enumerate(range(frames[0], frames[-1] + 1)):
            expected = skel[f][pid] if pid in skel.get(f, {}) else np.full((17, 3), np.nan)
            np.testing.assert_allclose(points[k][:17], expected, atol=1e-5)  # NaN where not seen (jsonl: 5 decimals)


def test_trc_gaps_and_unseen_joints_are_nan(tmp_path):
    """Frames a person misses and joints not triangulated stay in their columns, as NaN."""
    rng = np.random.default_rng(0)
    joints = {f: rng.normal(size=(17, 3)) for f in (2, 5)}
    joints[5][3] = np.nan                                  # l_ear not triangulated in frame 5
    skel = {2: {7: joints[2]}, 5: {7: joints[5]}, 3: {}}    # person 7 missing in frames 3 and 4
    paths = outputs.write_trc_files(tmp_path / "trc", skel, fps=25.0)
    assert [p.name for p in paths] == ["person_7.trc"]
    header, points = read_trc(paths[0])
    assert header["Frame#"] == [3, 4, 5, 6] and header["NumFrames"] == 4
    np.testing.assert_allclose(header["Time"], [0.08, 0.12, 0.16, 0.20])
    assert header["Markers"][:3] == ["Nose", "LEye", "REye"] and header["Markers"][-2:] == ["Hip", "Neck"]
    np.testing.assert_allclose(points[0, :17], joints[2], atol=1e-6)
    np.testing.assert_allclose(points[0, 17], joints[2][[11, 12]].mean(0), atol=1e-6)   # Hip: mid-hips
    np.testing.assert_allclose(points[0, 18], joints[2][[5, 6]].mean(0), atol=1e-6)     # Neck: mid-shoulders
    assert np.isnan(points[1:3]).all()
    np.testing.assert_allclose(points[3, :17], joints[5], atol=1e-6)   # NaN l_ear, the others in place


def test_trc_frame_rate_comes_from_the_videos(scene, tmp_path):
    import cv2

    cameras = load_scene(scene).cameras
    (tmp_path / "videos").mkdir()
    for name in cameras:
        writer = cv2.VideoWriter(str(tmp_path / "videos" / f"{name}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                 12.0, (32, 32))
        writer.write(np.zeros((32, 32, 3), np.uint8))
        writer.release()
    with_videos = Scene(root=tmp_path, cameras=cameras)
    assert outputs.trc_settings(with_videos, None, "camera")["fps"] == 12.0
    assert outputs.trc_settings(with_videos, 50.0, "camera") == {
        "fps": 50.0, "fps_source": "option", "axes": "as the world frame (camera)"}


@pytest.mark.slow
def test_keypoint_index_maps_database_rows(out, scene):
    """Row r of the database's keypoints of a camera is the joint named by keypoints_index.npz."""
    import pycolmap

    index = np.load(out / "keypoints_index.npz")
    s = load_scene(scene)
    ids = read_identities(scene / "gt" / "identities.jsonl")
    with pycolmap.Database.open(str(out / "database.db")) as db:
        for cam in index["cameras"]:
            image = db.read_image_with_name(str(cam))
            kps = db.read_keypoints(image.image_id)
            keys = index[f"keys_{cam}"]
            assert len(kps) == len(keys) > 0
            for r in np.linspace(0, len(keys) - 1, 20).astype(int):
                f, pid, j = keys[r]
                entry = list(ids[(str(cam), int(f))]).index(pid)
                xy = s.poses[str(cam)][int(f)].keypoints[entry, j, :2]
                np.testing.assert_allclose(kps[r, :2], xy + 0.5, atol=1e-3)  # COLMAP pixel convention
            assert not np.isin(keys[:, 2], skeleton.FACE_JOINTS).any()  # face joints off by default


@pytest.mark.slow
def test_fixed_cameras_keep_the_gt_poses(scene, gt, tmp_path):
    fixed = {n: [R.tolist(), t.tolist()] for n, (R, t) in gt.cam_from_world.items()}
    out = reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out",
                           {"fixed_cam_from_world": fixed})
    poses = read_cam_from_world(out)
    report = json.loads((out / "report.json").read_text())
    assert report["mapper_runs"] == [] and report["mapper_run_kept"] is None  # no mapper with fixed poses
    for n, (R, t) in gt.cam_from_world.items():
        np.testing.assert_allclose(poses[n][0], R, atol=1e-9)
        np.testing.assert_allclose(poses[n][1], t, atol=1e-9)
    skel = read_skeletons(out / "skeletons.jsonl")
    pred = np.stack([j for p in skel.values() for j in p.values()])
    truth = np.stack([gt.joints3d[f][i] for f, p in skel.items() for i in p])
    assert mpjpe(pred, truth) < 0.025  # GT world frame, metres, no alignment


# ----------------------------------------------------------------------------- failures

@pytest.mark.slow
def test_camera_sharing_no_one_is_reported(scene, tmp_path):
    ids = read_identities(scene / "gt" / "identities.jsonl")
    lonely = {k: (np.where(v >= 0, v + 100, v) if k[0] == "cam3" else v) for k, v in ids.items()}
    write_identities(tmp_path / "ids.jsonl", lonely)
    out = reconstruct.main(scene, tmp_path / "ids.jsonl", tmp_path / "out")
    report = json.loads((out / "report.json").read_text())
    assert "cam3" not in report["cameras_registered"] and len(report["cameras_registered"]) == 4
    assert "shares no matched people" in report["cameras_not_registered"]["cam3"]
    rigs = json.loads((out / "rig.json").read_text())
    assert len(rigs[0]["cameras"]) == 4


@pytest.mark.slow
def test_nothing_registered_fails_and_writes_nothing(scene, tmp_path, caplog):
    from pme_sfm import cli

    ids = read_identities(scene / "gt" / "identities.jsonl")
    # every camera sees different ids: no correspondences at all
    cams = sorted({c for c, _ in ids})
    disjoint = {k: np.where(v >= 0, v + 100 * cams.index(k[0]), v) for k, v in ids.items()}
    write_identities(tmp_path / "ids.jsonl", disjoint)
    with pytest.raises(reconstruct.ReconstructionError, match="shares no matched people"):
        reconstruct.main(scene, tmp_path / "ids.jsonl", tmp_path / "out")
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["ids.jsonl"]  # no temporary folder left
    code = cli.main(["reconstruct", str(scene), "--identities", str(tmp_path / "ids.jsonl"),
                     "-o", str(tmp_path / "out")])
    assert code == 1 and not (tmp_path / "out").exists()
    assert "cam0: shares no matched people" in caplog.text


@pytest.mark.slow
def test_no_run_agreeing_with_the_pairs_is_said_and_still_exported(scene, tmp_path, caplog):
    """With a limit no model can meet, every restart is made, the best run is kept and a warning says why."""
    import logging

    with caplog.at_level(logging.WARNING):
        out = reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out",
                               {"max_two_view_disagreement_deg": 1e-6, "mapper_restarts": 3})
    runs = json.loads((out / "report.json").read_text())["mapper_runs"]
    assert len(runs) == 3 and not any(r["agrees_with_pairs"] for r in runs)
    assert "depth-reversed" in caplog.text
    assert len(read_cam_from_world(out)) == len(load_scene(scene).cameras)


@pytest.mark.slow
def test_interrupted_export_leaves_no_output(scene, tmp_path, monkeypatch):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "old.txt").write_text("previous run")
    (tmp_path / "out" / atomic.MARKER).write_text("{}")  # a folder pme_sfm wrote

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(outputs, "write_cameras_ply", interrupted)
    with pytest.raises(KeyboardInterrupt):
        reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # the previous output is intact, and no temporary entry is left
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted([atomic.MARKER, "old.txt"])


@pytest.mark.parametrize("config, message", [
    ({"mapper": "magic"}, "mapper"),
    ({"no_such_option": 1}, "unknown option"),
    ({"origin_camera": "camX"}, "origin camera 'camX'"),
    ({"camera_distance": ["cam0", "camX", 1.0]}, "camera distance"),
    ({"joint_noise_px": 0}, "joint_noise_px"),
    ({"skeleton_source": "colmap"}, "skeleton_source"),
    ({"fps": 0}, "fps"),
    ({"fps": True}, "fps"),
    ({"max_two_view_disagreement_deg": 0}, "max_two_view_disagreement_deg"),
    ({"max_two_view_disagreement_deg": "30"}, "max_two_view_disagreement_deg"),
])
def test_bad_options_raise_input_error(scene, tmp_path, config, message):
    with pytest.raises(InputError, match=message):
        reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out", config)
    assert not (tmp_path / "out").exists()


def test_missing_identities_file(scene, tmp_path):
    with pytest.raises(InputError, match="nope.jsonl"):
        reconstruct.main(scene, tmp_path / "nope.jsonl", tmp_path / "out")


# ----------------------------------------------------------------------------- CLI

@pytest.mark.slow
def test_cli_runs_and_refuses_to_overwrite(scene, tmp_path):
    from pme_sfm import cli

    args = ["reconstruct", str(scene), "--identities", str(scene / "gt" / "identities.jsonl"),
            "-o", str(tmp_path / "out"), "--text", "--world-frame", "floor", "--joint-noise-px", "2.5"]
    assert cli.main(args) == 0
    import pycolmap

    text = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0_text"))
    assert text.num_reg_images() == 5
    assert json.loads((tmp_path / "out" / "report.json").read_text())["frame"]["world_frame"] == "floor"
    assert cli.main(args) == 2  # exists, no --overwrite
    assert cli.main(args + ["--overwrite"]) == 0


def test_cli_help(capsys):
    from pme_sfm import cli

    with pytest.raises(SystemExit) as e:
        cli.main(["reconstruct", "--help"])
    assert e.value.code == 0
    assert "--camera-distance" in capsys.readouterr().out


@pytest.mark.slow
def test_evaluation_reports_limbs_and_the_gt_leg_prior(out, scene):
    from pme_sfm.evaluation.ground_truth import evaluate, format_limb_table, gt_lower_leg_m

    info = json.loads((scene / "gt" / "info.json").read_text())
    legs = sorted(info["lower_leg_m"].values())
    assert legs[0] <= gt_lower_leg_m(scene) <= legs[-1]
    figures = evaluate(scene, out)
    assert set(figures["pcp_per_limb"]) >= {"head", "torso", "l_lower_arm"}
    assert min(figures["pcp_per_limb"].values()) >= 95.0
    table = format_limb_table({"run": figures})
    assert table.splitlines()[0].startswith("| run | r_lower_leg") and "| run | 1" in table.splitlines()[2]
    report = json.loads((out / "report.json").read_text())
    assert set(report["skeletons"]["left_right_relabelled"]) <= set(report["cameras"])


@pytest.mark.slow
def test_evaluation_of_two_registered_cameras_says_so_instead_of_failing(out, scene, tmp_path):
    """Two cameras cannot be aligned with the GT by a similarity: the figures say what registered."""
    import shutil

    import pycolmap

    from pme_sfm.evaluation.ground_truth import evaluate, format_table

    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    rec = pycolmap.Reconstruction(str(copy / "sparse" / "0"))
    for frame_id in sorted(rec.reg_frame_ids())[2:]:
        rec.deregister_frame(frame_id)
    rec.write(str(copy / "sparse" / "0"))
    figures = evaluate(scene, copy)
    assert figures["registered"] == "2/5" and len(figures["missing"]) == 3
    assert "rotation_deg_max" not in figures
    assert format_table({"two": figures}).splitlines()[2].startswith("| two | 2/5 | - |")


@pytest.mark.slow
def test_mapping_on_a_subset_of_frames_keeps_cameras_and_covers_every_frame(scene, tmp_path):
    """max_mapping_frames: the mapper sees an evenly spread subset; the skeletons still cover every
    frame, the cameras stay where the full run puts them."""
    ids = scene / "gt" / "identities.jsonl"
    full = reconstruct.main(scene, ids, tmp_path / "full", {"max_mapping_frames": None})
    part = reconstruct.main(scene, ids, tmp_path / "part", {"max_mapping_frames": 15})
    report = json.loads((part / "report.json").read_text())
    assert len(report["mapping_frames"]["frames"]) == 15
    assert json.loads((full / "report.json").read_text())["mapping_frames"]["frames"] is None
    assert read_skeletons(part / "skeletons.jsonl").keys() == read_skeletons(full / "skeletons.jsonl").keys()
    gt = read_gt(scene)
    errors = {name: camera_errors(read_cam_from_world(out), gt.cam_from_world) for name, out in
              (("full", full), ("part", part))}
    assert errors["part"]["rotation_deg_max"] < errors["full"]["rotation_deg_max"] + 0.2


def test_pair_verification_in_threads_is_the_sequential_one(synth_scene):
    """Camera pairs verified in threads (RANSAC per pair): the same geometries and inliers as one thread."""
    from pme_sfm.reconstruction.pairs import find_correspondences, verify_pairs

    root = synth_scene("default", num_frames=20, num_cameras=8, features=False)
    s, ids = load_scene(root), read_identities(root / "gt" / "identities.jsonl")
    verified = {}
    for threads in (1, 2):
        conf = reconstruct.merge_conf({"threads": threads})
        corr = find_correspondences(s, ids, conf)
        verified[threads] = verify_pairs(s, corr, {**conf, **corr.thresholds}).geometries
    assert len(verified[1]) == 28  # all pairs of 8 cameras
    assert verified[2].keys() == verified[1].keys()
    for pair, g in verified[1].items():
        assert np.array_equal(verified[2][pair].E, g.E) and np.array_equal(verified[2][pair].inliers, g.inliers)
