"""Synthetic scenes: valid scene folders, deterministic, realistic detections and calibrated features."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pme_sfm import cli
from pme_sfm.errors import InputError
from pme_sfm.scene import load_scene, read_gt
from pme_sfm.skeleton import LOWER_LEGS
from pme_sfm.synth import appearance, observe, synthesize
from pme_sfm.synth.synthesize import generate_scene, resolve_config

PRESETS = ["default", "easy", "shelf_like", "crowded"]


def test_shipped_presets_are_listed_and_complete():
    listed = synthesize.list_presets()
    assert set(PRESETS) <= set(listed)
    for name in PRESETS:
        data = json.loads((synthesize.SCENES_DIR / f"{name}.json").read_text())
        assert set(data) == set(synthesize.DEFAULT_CONFIG), name  # preset files are full configs
        assert listed[name]


@pytest.mark.parametrize("preset", PRESETS)
def test_preset_writes_a_scene_that_reads_back(synth_scene, preset):
    root = synth_scene(preset, num_frames=12)
    cfg = resolve_config(preset, {"num_frames": 12})
    scene = load_scene(root)
    gt = read_gt(root)
    assert len(scene.cameras) == cfg["num_cameras"]
    assert scene.frames == list(range(12))
    assert all(len(scene.poses[c]) == 12 for c in scene.cameras)
    cameras, poses, gt_mem = generate_scene(cfg)
    for cam in cameras:
        assert scene.cameras[cam].model == cameras[cam].model
        np.testing.assert_allclose(scene.cameras[cam].params, cameras[cam].params)
        for f in range(12):
            np.testing.assert_allclose(scene.poses[cam][f].keypoints, poses[cam][f].keypoints, atol=6e-4)
            np.testing.assert_array_equal(gt.identities[(cam, f)], gt_mem.identities[(cam, f)])
            assert len(gt.identities[(cam, f)]) == len(scene.poses[cam][f])
            if cfg["features"] and len(poses[cam][f]):
                assert scene.poses[cam][f].features.shape == (len(poses[cam][f]), cfg["feature_dim"])
    assert set(gt.cam_from_world) == set(scene.cameras)
    assert sorted(gt.joints3d) == list(range(12))
    assert len(gt.joints3d[0]) == cfg["num_people"]
    info = gt.info
    assert info["preset"] == preset and info["seed"] == cfg["seed"]
    assert info["scene_size_m"] > 0 and info["area_size_m"] == cfg["area_size_m"]
    # the recorded lower-leg length is the knee-ankle distance of the GT joints
    for pid, length in info["lower_leg_m"].items():
        j = gt.joints3d[5][int(pid)]
        for knee, ankle in LOWER_LEGS:
            assert np.linalg.norm(j[knee] - j[ankle]) == pytest.approx(length, abs=1e-4)
        assert 0.2 < length / info["stature_m"][pid] < 0.3
    for R, _ in gt.cam_from_world.values():
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)


def test_world_and_cameras_are_realistic():
    cameras, _, gt = generate_scene(resolve_config("default", {"num_frames": 30}))
    J = np.array([[gt.joints3d[f][p] for p in sorted(gt.joints3d[f])] for f in sorted(gt.joints3d)])
    assert J[..., 2].min() > -0.05 and 1.4 < J[..., 2].max() < 2.0  # z up, floor at 0
    statures = np.array(list(gt.info["stature_m"].values()))
    assert ((statures >= 1.55) & (statures <= 1.95)).all()
    for name, (R, t) in gt.cam_from_world.items():
        centre = -R.T @ t
        assert 1.0 <= centre[2] <= 3.5
        # every camera looks towards the area: the area centre projects inside the image
        pc = R @ np.array([0.0, 0.0, 1.0]) + t
        assert pc[2] > 0
        u, v = cameras[name].project(pc[None])[0]
        assert 0 <= u < cameras[name].width and 0 <= v < cameras[name].height


def test_deterministic_for_a_seed():
    cfg = resolve_config("default", {"num_frames": 8})
    _, poses_a, gt_a = generate_scene(cfg)
    _, poses_b, gt_b = generate_scene(cfg)
    _, poses_c, _ = generate_scene({**cfg, "seed": 1})
    for cam in poses_a:
        for f in poses_a[cam]:
            np.testing.assert_array_equal(poses_a[cam][f].keypoints, poses_b[cam][f].keypoints)
            np.testing.assert_array_equal(poses_a[cam][f].features, poses_b[cam][f].features)
            np.testing.assert_array_equal(gt_a.identities[(cam, f)], gt_b.identities[(cam, f)])
    assert any(not np.array_equal(poses_a[c][0].keypoints, poses_c[c][0].keypoints) for c in poses_a
               if c in poses_c and len(poses_a[c][0]) == len(poses_c[c][0]))


def test_features_off_keeps_the_keypoints():
    cfg = resolve_config("default", {"num_frames": 6})
    _, with_f, _ = generate_scene(cfg)
    _, without, _ = generate_scene({**cfg, "features": False})
    for cam in with_f:
        for f in with_f[cam]:
            assert without[cam][f].features is None
            np.testing.assert_array_equal(with_f[cam][f].keypoints, without[cam][f].keypoints)


@pytest.mark.parametrize("seed", [0, 1])
def test_default_features_match_the_real_reid_model(seed):
    """Real person-reidentification-retail-0287 on real views: same person 0.37, different 0.08."""
    _, poses, gt = generate_scene(resolve_config("default", {"num_frames": 40, "seed": seed}))
    stats = appearance.cross_view_cosines(poses, gt.identities)
    assert stats["same"] == pytest.approx(0.37, abs=0.03)
    assert stats["different"] == pytest.approx(0.08, abs=0.03)
    for cam, frames in poses.items():
        for pf in frames.values():
            if len(pf):
                np.testing.assert_allclose(np.linalg.norm(pf.features, axis=1), 1.0, atol=1e-6)


def _max_of_sign_voting(track: np.ndarray) -> np.ndarray:
    sign = np.where(np.sign(track).sum(0) >= 0, 1.0, -1.0)
    return sign * np.where(np.sign(track) == sign, np.abs(track), 0).max(0)


def test_features_are_view_dependent_flip_signs_and_tracks_help():
    """Front vs back views differ; small elements flip; 10-frame sign voting separates people better."""
    rng = np.random.default_rng(0)
    model = appearance.AppearanceModel(2, ["a", "b"], 20, rng)
    n = 400
    person = np.zeros(n, int)
    front = model.features("a", np.zeros(n, int), person, np.zeros(n), np.zeros(n))
    front_b = model.features("b", np.zeros(n, int), person, np.full(n, 0.2), np.zeros(n))
    back = model.features("b", np.zeros(n, int), person, np.full(n, np.pi), np.zeros(n))
    assert np.mean(np.sum(front * front_b, 1)) > np.mean(np.sum(front * back, 1)) + 0.04
    # frame to frame in one camera, some dimensions flip sign, mostly small ones
    f = np.arange(20)
    seq = model.features("a", f, np.zeros(20, int), np.zeros(20), np.zeros(20))
    flips = np.sign(seq[1:]) != np.sign(seq[:-1])
    assert 0.05 < flips.mean() < 0.5
    assert np.abs(seq[1:][flips]).mean() < 0.8 * np.abs(seq[1:][~flips]).mean()
    no_flip = appearance.AppearanceModel(2, ["a", "b"], 20, np.random.default_rng(0), sign_flip_prob=0.0)
    seq0 = no_flip.features("a", f, np.zeros(20, int), np.zeros(20), np.zeros(20))
    assert flips.mean() > (np.sign(seq0[1:]) != np.sign(seq0[:-1])).mean() + 0.05

    # on a scene: per-frame vs 10-frame track features (GT tracks), cross-view separation
    _, poses, gt = generate_scene(resolve_config("crowded", {"num_frames": 30, "num_cameras": 4}))
    single, tracked = {}, {}
    for cam, frames in poses.items():
        hist: dict[int, list] = {}
        for fr in sorted(frames):
            for feat, pid in zip(frames[fr].features, gt.identities[(cam, fr)]):
                if pid >= 0:
                    hist.setdefault(pid, []).append(feat)
                    if fr == 29:
                        single[(cam, pid)] = feat
                        tracked[(cam, pid)] = _max_of_sign_voting(np.array(hist[pid][-10:]))

    def gap(feats):
        keys = list(feats)
        v = np.array([feats[k] for k in keys])
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        cos = v @ v.T
        same = [cos[i, j] for i in range(len(keys)) for j in range(len(keys))
                if keys[i][0] != keys[j][0] and keys[i][1] == keys[j][1]]
        diff = [cos[i, j] for i in range(len(keys)) for j in range(len(keys))
                if keys[i][0] != keys[j][0] and keys[i][1] != keys[j][1]]
        return np.mean(same) - np.mean(diff)

    assert gap(tracked) > gap(single) + 0.05


def test_observation_rates_follow_the_config():
    cfg = resolve_config("crowded", {"num_frames": 40, "dropout_rate": 0.05, "outlier_rate": 0.02,
                                     "low_score_rate": 0.04, "spurious_rate": 0.3})
    _, poses, gt = generate_scene(cfg)
    s = gt.info["stats"]
    reported = (1 - s["face_hidden_fraction"] - s["occluded_degraded_fraction"]
                - s["occluded_missing_fraction"])
    # the per-joint rates apply to visible, unoccluded joints
    assert s["dropout_fraction"] / reported == pytest.approx(0.05, rel=0.2)
    assert s["outlier_fraction"] / reported == pytest.approx(0.02, rel=0.25)
    assert s["low_score_fraction"] / reported == pytest.approx(0.04, rel=0.2)
    assert s["occluded_degraded_fraction"] + s["occluded_missing_fraction"] > 0.03  # people hide others
    assert s["spurious_per_camera_frame"] == pytest.approx(0.3, rel=0.25)
    n_spurious = sum(int((ids == -1).sum()) for ids in gt.identities.values())
    assert n_spurious == s["spurious_detections"] > 0
    # file order carries no identity: GT ids are not sorted in most multi-person files
    orders = [ids for ids in gt.identities.values() if len(ids) >= 3]
    assert np.mean([np.all(np.diff(ids[ids >= 0]) > 0) for ids in orders]) < 0.5
    # scores are OpenPose-like: in [0, 1], missing joints are (0, 0, 0)
    kp = np.concatenate([pf.keypoints for fr in poses.values() for pf in fr.values() if len(pf)])
    assert kp[..., 2].min() >= 0 and kp[..., 2].max() <= 1
    assert np.all(kp[kp[..., 2] == 0][:, :2] == 0)
    assert 0.01 < np.mean(kp[..., 2] == 0) < 0.5


def test_occlusion_hides_a_joint_behind_a_nearer_body():
    centre = np.zeros(3)
    joints = np.zeros((1, 2, 17, 3))
    joints[0, 0, :, 2] = 5.0                  # person 0: all joints 5 m ahead on the optical axis
    joints[0, 1, :, 2] = 2.5                  # person 1 in between
    joints[0, 1, :, 1] = np.linspace(-0.8, 0.8, 17)
    a = joints[:, :, :12].copy()
    b = a + [0, 0.01, 0]
    radii = np.full((2, 12), 0.1)
    occluded, occluder = observe.occlusion(centre, joints, a, b, radii)
    assert occluded[0, 0].all() and (occluder[0, 0] == 1).all()
    assert not occluded[0, 1].any()           # the nearer person is not hidden by the farther one


def test_projections_match_the_keypoints_within_noise():
    cfg = resolve_config("default", {"num_frames": 30})
    cameras, _, gt = generate_scene(cfg)
    from pme_sfm.synth import people
    # re-run one camera's observation to get the per-joint flags
    bodies_J = np.array([[gt.joints3d[f][p] for p in range(cfg["num_people"])] for f in range(30)])
    name = next(iter(cameras))
    R, t = gt.cam_from_world[name]
    statures = np.array([gt.info["stature_m"][str(p)] for p in range(cfg["num_people"])])
    heading = np.zeros(bodies_J.shape[:2])
    obs = observe.observe_camera(cameras[name], R, t, bodies_J, heading, heading,
                                 people.body_capsules(bodies_J, statures), np.random.default_rng(0),
                                 noise_px=2.5)
    clean = obs.flags == observe.CLEAN
    assert clean.sum() > 500
    proj = cameras[name].project((bodies_J.reshape(-1, 3) @ R.T + t)).reshape(bodies_J.shape[:3] + (2,))
    err = np.linalg.norm(obs.keypoints[..., :2] - proj, axis=-1)[clean]
    assert 1.0 < np.median(err) < 8.0 and np.percentile(err, 99) < 25
    assert (obs.keypoints[..., 2][clean] >= 0.3).all()
    outl = obs.flags == observe.OUTLIER
    if outl.any():
        assert np.median(np.linalg.norm(obs.keypoints[..., :2] - proj, axis=-1)[outl]) > 15


def test_scene_keypoints_agree_with_gt_projection(synth_scene):
    """On the written scene: the detection with a GT id lies on that person's projected joints."""
    root = synth_scene("default", num_frames=12)
    scene, gt = load_scene(root), read_gt(root)
    errs = []
    for cam, frames in scene.poses.items():
        R, t = gt.cam_from_world[cam]
        for f, pf in frames.items():
            for kp, pid in zip(pf.keypoints, gt.identities[(cam, f)]):
                if pid < 0:
                    continue
                proj = scene.cameras[cam].project(gt.joints3d[f][pid] @ R.T + t)
                ok = kp[:, 2] >= 0.5
                errs.extend(np.linalg.norm(kp[ok, :2] - proj[ok], axis=1))
    assert np.median(errs) < 6.0 and np.percentile(errs, 95) < 15


@pytest.mark.parametrize("overrides", [{"no_such_option": 1}, {"num_cameras": 1}, {"noise_px": -1},
                                       {"dropout_rate": 2.0}, {"feature_weights": {"bogus": 1}},
                                       {"image_sizes": [[0, 10]]}])
def test_bad_overrides_are_input_errors(tmp_path, overrides):
    with pytest.raises(InputError):
        synthesize.main(tmp_path / "s", overrides=overrides)
    assert not (tmp_path / "s").exists()


def test_unknown_preset_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="preset"):
        synthesize.main(tmp_path / "s", preset="no_such_preset")


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "scene"
    argv = ["synth", str(out), "--preset", "easy", "--cameras", "3", "--people", "2", "--frames", "5",
            "--seed", "7", "--no-features", "--set", "noise_px=1.5"]
    assert cli.main(argv) == 0
    scene, gt = load_scene(out), read_gt(out)
    assert len(scene.cameras) == 3 and scene.frames == list(range(5)) and not scene.has_features
    assert gt.info["seed"] == 7 and gt.info["config"]["noise_px"] == 1.5
    assert cli.main(argv) == 2                     # exists, no --overwrite
    assert cli.main(argv + ["--overwrite"]) == 0
    assert cli.main(["synth", str(tmp_path / "x"), "--set", "bogus=1"]) == 2
    assert not (tmp_path / "x").exists()
    capsys.readouterr()
    assert cli.main(["synth", "--list-presets"]) == 0
    listing = capsys.readouterr().out
    assert all(p in listing for p in PRESETS)
    with pytest.raises(SystemExit) as e:
        cli.main(["synth", "--help"])
    assert e.value.code == 0


@pytest.mark.parametrize("size_px", [0.0, 2.0, 20.0])
def test_square_noise_stays_in_its_square_and_keeps_missing_joints(size_px):
    from pme_sfm.synth.perturb import square_noise

    rng = np.random.default_rng(0)
    kp = np.concatenate([rng.uniform(0, 1000, (50, 17, 2)), rng.uniform(0.1, 1, (50, 17, 1))], axis=-1)
    kp[::3, 5] = 0  # missing joints: (0, 0, 0)
    noisy = square_noise(kp, size_px, seed=7)
    seen = kp[..., 2] > 0
    offset = noisy[..., :2] - kp[..., :2]
    assert np.all(np.abs(offset) <= size_px / 2) and np.array_equal(noisy[..., 2], kp[..., 2])
    assert np.all(noisy[~seen] == 0)
    if size_px:
        # uniform over the square: both axes spread to its edges, centred on the joint
        assert np.abs(offset[seen]).max() > 0.45 * size_px and abs(offset[seen].mean()) < 0.05 * size_px
        assert np.allclose(offset[seen].std(axis=0), size_px / np.sqrt(12), rtol=0.05)
    assert np.array_equal(noisy, square_noise(kp, size_px, seed=7))


def test_square_noise_refuses_a_negative_square_and_a_wrong_shape():
    from pme_sfm.synth.perturb import square_noise

    with pytest.raises(ValueError, match="size_px"):
        square_noise(np.zeros((1, 17, 3)), -1, seed=0)
    with pytest.raises(ValueError, match="keypoints.shape"):
        square_noise(np.zeros((1, 17, 2)), 2, seed=0)
