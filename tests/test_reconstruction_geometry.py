"""Unit tests of the reconstruction's geometry: keys, correspondences, robust DLT, scale, frames."""
from __future__ import annotations

import numpy as np
import pytest

from pme_sfm import geometry, skeleton
from pme_sfm.reconstruction import correspondences, mapping, scale, skeletons
from pme_sfm.scene import Camera, PoseFrame, Scene


def test_keys_pack_round_trip_and_keep_order():
    rng = np.random.default_rng(0)
    keys = np.stack([rng.integers(0, 100000, 500), rng.integers(0, 1000, 500), rng.integers(0, 17, 500)], 1)
    packed = correspondences.pack_keys(keys)
    np.testing.assert_array_equal(correspondences.unpack_keys(packed), keys)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    assert np.all(np.diff(packed[order]) >= 0)


def test_observations_threshold_and_drop_ambiguous_ids():
    cam = Camera("a", "PINHOLE", 100, 100, [100, 100, 50, 50])
    kp = np.zeros((3, 17, 3))
    kp[..., :2] = 10
    kp[..., 2] = 0.9
    kp[0, 5, 2] = 0.2  # below threshold
    scene = Scene(root=None, cameras={"a": cam}, poses={"a": {0: PoseFrame(kp)}})
    obs = correspondences.build_observations(scene, {("a", 0): np.array([7, 3, 3])},
                                             joints=skeleton.BODY_JOINTS, min_score=0.3)
    keys = obs.keys["a"]
    assert set(keys[:, 1]) == {7}  # id 3 appears twice in the view: both entries dropped
    assert len(keys) == len(skeleton.BODY_JOINTS) - 1 and 5 not in keys[:, 2]
    assert obs.duplicate_ids == {"a": 2}


def ring_of_cameras(num_cameras: int) -> np.ndarray:
    """[C x 3 x 4] cam_from_world of cameras on a circle of radius 4 m at 1.5 m height, looking at the origin."""
    poses = []
    for k in range(num_cameras):
        a = 2 * np.pi * k / num_cameras
        C = np.array([4 * np.cos(a), 4 * np.sin(a), 1.5])
        z = -C / np.linalg.norm(C)
        x = np.cross(z, [0, 0, 1.0]); x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses.append(np.c_[R, -R @ C])
    return np.stack(poses)


def test_robust_dlt_drops_an_outlier_view():
    rng = np.random.default_rng(1)
    P = ring_of_cameras(4)
    X = rng.uniform(-1, 1, (50, 3))
    Xc = np.einsum("cij,nj->nci", P[:, :, :3], X) + P[None, :, :, 3]
    uv = Xc[..., :2] / Xc[..., 2:3]
    uv[:10, 2] += 0.05  # 50 px at f = 1000 in view 2
    valid = np.ones((50, 4), bool)
    est, used, err = geometry.triangulate_dlt(P, uv, valid, np.full(4, 1000.0), max_error_px=4.0)
    np.testing.assert_allclose(est, X, atol=1e-6)
    assert not used[:10, 2].any() and used[10:].all()
    # two views only, one corrupt: cannot be told apart, so the point is rejected
    valid2 = np.zeros_like(valid); valid2[:, [1, 2]] = True
    est2, _, _ = geometry.triangulate_dlt(P, uv, valid2, np.full(4, 1000.0), max_error_px=4.0)
    assert np.isnan(est2[:10]).all() and np.isfinite(est2[10:]).all()


def test_scale_and_origin_frame():
    legs = {f: {0: np.full((17, 3), np.nan)} for f in range(20)}
    for f in range(20):
        legs[f][0][13] = [0, 0, 0]
        legs[f][0][15] = [0, 0, 2.0 + 0.01 * (f % 3)]
    factor, info = scale.scale_from_lower_legs(legs, lower_leg_m=0.5)
    assert factor == pytest.approx(0.5 / 2.01)
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    t = np.array([1.0, 2, 3])
    sim = scale.camera_origin_frame(R, t, 2.0)
    # the origin camera's centre goes to the world origin and its axes to the world's: a point at
    # depth d on its optical axis lands at (0, 0, 2 d) (metric factor 2)
    centre = -R.T @ t
    np.testing.assert_allclose(sim.apply(centre), 0, atol=1e-12)
    np.testing.assert_allclose(sim.apply(centre + R.T @ [0, 0, 1.5]), [0, 0, 3.0], atol=1e-12)
    np.testing.assert_allclose(sim.apply(centre + R.T @ [1.0, 0, 0]), [2.0, 0, 0], atol=1e-12)
    with pytest.raises(ValueError, match="lower legs"):
        scale.scale_from_lower_legs({0: {0: np.full((17, 3), np.nan)}})


def test_statures_from_legs_weigh_people_alike_and_skip_fragments():
    """Person 0 (1.60 m) in 30 frames, person 1 (1.90 m) in 5, a fragment with one thigh, person 2
    (1.80 m) in 12: the median person is 1.80 m whatever the frame counts; the fragment is left out."""
    from pme_sfm.skeleton import JOINT_INDEX as J

    def legs(stature):
        j = np.full((17, 3), np.nan)
        for side in ("l", "r"):
            j[J[f"{side}_hip"]] = [0, 0, 0.53 * stature]
            j[J[f"{side}_knee"]] = [0, 0, (0.53 - 0.245) * stature]
            j[J[f"{side}_ankle"]] = [0, 0, (0.53 - 0.245 - 0.246) * stature]
        return j

    frag = np.full((17, 3), np.nan)
    frag[J["l_hip"]], frag[J["l_knee"]] = [0, 0, 1.0], [0, 0, 0.2]
    skel = {f: {0: legs(1.6)} for f in range(30)}
    for f in range(5):
        skel[f][1] = legs(1.9)
    for f in range(12):
        skel[f][2] = legs(1.8)
    skel[0][7] = frag
    statures = scale.person_statures(skel, min_measures=10)
    assert set(statures) == {0, 1, 2}  # 5 frames x 4 bones = 20 measures; the fragment has 1
    assert statures[0] == pytest.approx(1.6) and statures[1] == pytest.approx(1.9)
    factor, info = scale.scale_from_statures({f: {p: 2 * j for p, j in people.items()}
                                              for f, people in skel.items() if 7 not in people}, 1.75)
    assert factor == pytest.approx(1.75 / 3.6) and info["num_people"] == 3
    # one instant: nobody reaches min_measures, everyone counts
    assert set(scale.person_statures({0: skel[0]}, min_measures=10)) == {0, 1, 2, 7}
    with pytest.raises(ValueError, match="lower leg or thigh"):
        scale.scale_from_statures({0: {0: np.full((17, 3), np.nan)}})


def _ring_cameras(num: int, radius: float = 4.0):
    """num cameras on a circle at 1.5 m height looking at the origin: (names, {name: Camera}, poses)."""
    cams, poses = {}, {}
    for k in range(num):
        a = 2 * np.pi * k / num
        C = np.array([radius * np.cos(a), radius * np.sin(a), 1.5])
        z = -C / np.linalg.norm(C)
        x = np.cross(z, [0, 0, 1.0]); x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        name = f"c{k}"
        cams[name] = Camera(name, "PINHOLE", 1000, 800, [1000.0, 1000.0, 500.0, 400.0])
        poses[name] = (R, -R @ C)
    return list(cams), cams, poses


def test_robust_dlt_prefers_the_confident_pair_when_an_outlier_explains_itself():
    # three views, one a low-score outlier (30 px): the outlier drags a three-view DLT so that a good
    # view looks worst (dropping the worst view kept the outlier and gave a point 13 cm off); every
    # pair explains only itself, so the confident pair must win
    names, cams, poses = _ring_cameras(5)
    P = np.stack([np.c_[poses[c]] for c in names])
    X = np.array([[0.2, -0.1, 1.0]])
    Xc = np.einsum("cij,nj->nci", P[:, :, :3], X) + P[None, :, :, 3]
    uv = Xc[..., :2] / Xc[..., 2:3]
    uv[0, 1] += [0.03, 0.0]
    valid = np.array([[True, True, True, False, False]])
    scores = np.array([[0.9, 0.3, 0.8, 0.0, 0.0]])
    est, used, err = geometry.triangulate_dlt(P, uv, valid, np.full(5, 1000.0), max_error_px=4.0,
                                             weights=scores)
    np.testing.assert_allclose(est, X, atol=1e-9)
    assert used.tolist() == [[True, False, True, False, False]]
    # equal scores: a tie between pairs; still one of the self-consistent pairs, never a blend
    est_eq, used_eq, _ = geometry.triangulate_dlt(P, uv, valid, np.full(5, 1000.0), max_error_px=4.0)
    assert used_eq.sum() == 2 and err[0] < 1e-6


def _person_scene(names, cams, poses, swap_view: str | None, swap_pair=("l_wrist", "r_wrist")):
    """One person (17 joints, 3 frames) seen by every camera; in ``swap_view`` the labels of
    ``swap_pair`` are exchanged like a detector's left/right confusion."""
    rng = np.random.default_rng(0)
    J = rng.uniform(-0.4, 0.4, (17, 3)) + [0, 0, 1.0]
    # the two sides well apart so a swap is visible from every camera
    J[[skeleton.JOINT_INDEX[n] for n in skeleton.COCO17_JOINTS if n.startswith("l_")], 0] += 0.3
    J[[skeleton.JOINT_INDEX[n] for n in skeleton.COCO17_JOINTS if n.startswith("r_")], 0] -= 0.3
    poses_2d = {}
    for c in names:
        R, t = poses[c]
        px = cams[c].project(J @ R.T + t)
        kp = np.c_[px, np.full(17, 0.9)]
        if c == swap_view:
            a, b = (skeleton.JOINT_INDEX[n] for n in swap_pair)
            kp[[a, b]] = kp[[b, a]]
        poses_2d[c] = {f: PoseFrame(kp[None].copy()) for f in range(3)}
    scene = Scene(root=None, cameras=cams, poses=poses_2d)
    ids = {(c, f): np.array([5]) for c in names for f in range(3)}
    return J, correspondences.build_observations(scene, ids)


def test_left_right_swap_in_one_view_is_relabelled():
    names, cams, poses = _ring_cameras(4)
    J, obs = _person_scene(names, cams, poses, swap_view="c2")
    allk, X, used, _ = skeletons.triangulate_keys(obs, cams, poses, 4.0, 1.0)
    lw = skeleton.JOINT_INDEX["l_wrist"]
    keys = correspondences.unpack_keys(allk)
    assert not used[keys[:, 2] == lw, names.index("c2")].any()  # the swapped view is an outlier
    ok = np.isfinite(X).all(1)
    fixed, counts = skeletons.fix_left_right_swaps(obs, cams, poses, dict(zip(allk[ok], X[ok])), 4.0)
    assert counts == {"c0": 0, "c1": 0, "c2": 6, "c3": 0}  # both wrists in 3 frames
    row = np.flatnonzero((fixed.keys["c2"][:, 0] == 1) & (fixed.keys["c2"][:, 2] == lw))[0]
    R, t = poses["c2"]
    np.testing.assert_allclose(fixed.xy["c2"][row], cams["c2"].project((J[lw] @ R.T + t)[None])[0], atol=1e-6)
    assert (np.diff(correspondences.pack_keys(fixed.keys["c2"])) > 0).all()  # still sorted, unique
    # after relabelling, every view agrees
    _, X2, used2, _ = skeletons.triangulate_keys(fixed, cams, poses, 4.0, 1.0)
    assert used2.all()
    np.testing.assert_allclose(X2.reshape(3, 17, 3), np.broadcast_to(J, (3, 17, 3)), atol=1e-6)


def test_no_swap_no_relabelling():
    names, cams, poses = _ring_cameras(4)
    _, obs = _person_scene(names, cams, poses, swap_view=None)
    allk, X, _, _ = skeletons.triangulate_keys(obs, cams, poses, 4.0, 1.0)
    fixed, counts = skeletons.fix_left_right_swaps(obs, cams, poses, dict(zip(allk, X)), 4.0)
    assert sum(counts.values()) == 0
    for c in names:
        np.testing.assert_array_equal(fixed.keys[c], obs.keys[c])
        np.testing.assert_array_equal(fixed.xy[c], obs.xy[c])


# ----------------------------------------------------------------------------- skeleton clean-up

def _walking_person(num_frames: int = 40, noise_m: float = 0.005, seed: int = 0) -> np.ndarray:
    """[F x 17 x 3] a COCO-17 person (metres, z up) walking along x with small joint noise."""
    J = skeleton.JOINT_INDEX
    pose = np.zeros((17, 3))
    for name, xyz in {"nose": (0.1, 0, 1.62), "l_eye": (0.08, 0.03, 1.66), "r_eye": (0.08, -0.03, 1.66),
                      "l_ear": (0, 0.07, 1.64), "r_ear": (0, -0.07, 1.64),
                      "l_shoulder": (0, 0.2, 1.45), "r_shoulder": (0, -0.2, 1.45),
                      "l_elbow": (0, 0.25, 1.17), "r_elbow": (0, -0.25, 1.17),
                      "l_wrist": (0.1, 0.27, 0.93), "r_wrist": (0.1, -0.27, 0.93),
                      "l_hip": (0, 0.1, 0.95), "r_hip": (0, -0.1, 0.95),
                      "l_knee": (0.02, 0.1, 0.52), "r_knee": (0.02, -0.1, 0.52),
                      "l_ankle": (0, 0.1, 0.09), "r_ankle": (0, -0.1, 0.09)}.items():
        pose[J[name]] = xyz
    rng = np.random.default_rng(seed)
    walk = np.zeros((num_frames, 1, 3))
    walk[:, 0, 0] = 0.04 * np.arange(num_frames)
    return pose[None] + walk + rng.normal(0, noise_m, (num_frames, 17, 3))


def test_bone_outliers_blame_the_joint_that_moved_and_are_refilled():
    J = skeleton.JOINT_INDEX
    truth = _walking_person()
    bad = truth.copy()
    bad[20, J["r_wrist"]] += [0.0, 0.0, -0.15]   # a wrong wrist: only the lower arm changes length (x1.5)
    bad[25, J["l_elbow"]] += [0.4, 0.0, 0.0]     # a wrong elbow: both arm bones change (x1.7, x1.5)
    mask = skeletons.bone_outlier_mask(bad)
    expected = np.zeros_like(mask)
    expected[20, J["r_wrist"]] = expected[25, J["l_elbow"]] = True
    np.testing.assert_array_equal(mask, expected)  # 5 mm noise alone blames nothing

    skel = {f: {3: bad[f].copy()} for f in range(len(bad))}
    assert skeletons.reject_bone_outliers(skel, max_rel_dev=0.3) == 2
    assert np.isnan(skel[20][3][J["r_wrist"]]).all()
    assert skeletons.interpolate_gaps(skel, max_gap_frames=10) == 2
    assert np.linalg.norm(skel[20][3][J["r_wrist"]] - truth[20, J["r_wrist"]]) < 0.03
    assert np.linalg.norm(skel[25][3][J["l_elbow"]] - truth[25, J["l_elbow"]]) < 0.03
    assert skeletons.reject_bone_outliers(skel, max_rel_dev=0) == 0  # 0 = off


def test_median_filter_keeps_motion_and_removes_a_jump():
    J = skeleton.JOINT_INDEX
    ramp = _walking_person(noise_m=0.0)
    frames = [f for f in range(40) if f not in (30, 31)]  # a gap in the frame numbers
    skel = {f: {0: ramp[f].copy()} for f in frames}
    skel[10][0][J["l_knee"]] += [0.0, 0.0, 0.3]        # a one-frame jump
    skel[12][0][J["nose"]] = np.nan                    # missing stays missing
    assert skeletons.median_filter(skel, window_frames=1) == 0  # off
    skeletons.median_filter(skel, window_frames=5)
    out = np.stack([skel[f][0] for f in frames])
    ok = np.isfinite(out).all(-1)
    assert not ok[frames.index(12), J["nose"]] and ok.sum() == out.shape[0] * 17 - 1
    # a constant-velocity walk passes through a running median unchanged, the jump does not
    np.testing.assert_allclose(out[ok], ramp[frames][ok], atol=1e-12)


def test_shelf_head_rules_mvpose_and_voxelpose():
    from pme_sfm.evaluation import metrics

    pose = _walking_person(num_frames=1, noise_m=0.0)[0]
    J = skeleton.JOINT_INDEX
    mid_sho = 0.5 * (pose[J["l_shoulder"]] + pose[J["r_shoulder"]])
    d = pose[J["nose"]] - mid_sho
    mv = metrics.coco17_to_shelf14(pose)
    np.testing.assert_allclose(mv[12], mid_sho + d / 2)
    np.testing.assert_allclose(mv[13], mid_sho + d * [0.75, 0.75, 1.5])
    vp = metrics.coco17_to_shelf14(pose, head_rule="voxelpose")
    mid_ear = 0.5 * (pose[J["l_ear"]] + pose[J["r_ear"]])
    ear_bottom = 0.5 * (mid_sho + mid_ear)
    np.testing.assert_allclose(vp[12], 0.75 * mv[12] + 0.25 * ear_bottom)
    np.testing.assert_allclose(vp[13], 0.75 * mv[13] + 0.25 * (2 * mid_ear - ear_bottom))
    np.testing.assert_array_equal(vp[:12], mv[:12])
    with pytest.raises(ValueError, match="head_rule"):
        metrics.coco17_to_shelf14(pose, head_rule="ears")


def test_mapper_runs_stop_when_two_agree_and_the_largest_model_wins():
    from pme_sfm.reconstruction.restarts import _runs_agree, _size_key

    def run(registered, observations, agrees=True):
        return {"registered": registered, "observations": observations, "agrees_with_pairs": agrees}

    same = [run(4, 4812), run(4, 4815)]
    assert _runs_agree(same)
    fewer = [run(4, 4812), run(4, 3969)]
    assert not _runs_agree(fewer)
    assert _runs_agree(fewer + [run(4, 4800)])
    assert not _runs_agree([run(5, 100), run(4, 100)])
    # two depth-reversed runs that agree with each other do not stop the restarts ...
    reversed_pair = [run(4, 4034, agrees=False), run(4, 4049, agrees=False)]
    assert not _runs_agree(reversed_pair)
    assert not _runs_agree(reversed_pair + [run(4, 4770)])
    assert _runs_agree(reversed_pair + [run(4, 4770), run(4, 4775)])
    # ... and a run that agrees with the pairs wins over more cameras or observations
    assert max(reversed_pair + [run(3, 900)], key=_size_key) == run(3, 900)


def test_one_mapper_run_is_enough_only_when_complete_agreeing_and_large():
    from pme_sfm.reconstruction.restarts import _complete_and_large

    def run(registered, observations, agrees=True):
        return {"registered": registered, "observations": observations, "agrees_with_pairs": agrees}

    assert _complete_and_large(run(5, 33911), 5, 2000)
    assert not _complete_and_large(run(4, 33911), 5, 2000)   # a camera of a verified pair is missing
    assert not _complete_and_large(run(5, 33911, agrees=False), 5, 2000)  # depth-reversed
    assert not _complete_and_large(run(5, 124), 5, 2000)     # a single instant's few joints: two runs
    assert not _complete_and_large(run(5, 33911), 5, None)   # None: always two runs that agree
    assert not _complete_and_large(None, 5, 2000)            # the run made no model


def test_two_view_disagreement_measures_relative_rotations():
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from pme_sfm.reconstruction.mapping import two_view_disagreement_deg

    rng = np.random.default_rng(3)
    poses = {f"c{i}": (Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)) for i in range(4)}
    names = sorted(poses)
    exact = {(a, b): SimpleNamespace(R=poses[b][0] @ poses[a][0].T)
             for i, a in enumerate(names) for b in names[i + 1:]}
    assert two_view_disagreement_deg(poses, exact) == pytest.approx(0.0, abs=1e-5)
    tilt = Rotation.from_rotvec(np.radians(12.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    tilted = {k: SimpleNamespace(R=tilt @ g.R) for k, g in exact.items()}
    assert two_view_disagreement_deg(poses, tilted) == pytest.approx(12.0, abs=1e-4)
    # pairs of cameras the model did not register are skipped; none left -> None
    assert two_view_disagreement_deg({"c0": poses["c0"]}, exact) is None

@pytest.mark.parametrize("model, params", [("PINHOLE", [800, 820, 639.5, 359.5]),
                                           ("OPENCV", [800, 820, 630, 350, -0.2, 0.05, 0.001, -0.002])])
def test_frustum_corners_project_onto_the_image_corners(model, params):
    """The one frustum of the PLY, the preview and the viewer: its far corners are the image's corners."""
    cam = Camera(name="cam0", model=model, width=1280, height=720, params=params)
    angle = np.deg2rad(30)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([0.3, -0.1, 2.0])
    verts = geometry.frustum_vertices(cam, R, t, depth_m=1.5)
    np.testing.assert_allclose(verts[0], -R.T @ t, atol=1e-12)
    points_cam = verts[1:] @ R.T + t
    np.testing.assert_allclose(points_cam[:, 2], 1.5, atol=1e-9)
    # (OpenCV's undistortion is iterative: a fraction of a pixel at the corners of a strongly distorted lens)
    np.testing.assert_allclose(cam.project(points_cam), [[-0.5, -0.5], [1279.5, -0.5], [1279.5, 719.5], [-0.5, 719.5]],
                               atol=1e-3 if model == "PINHOLE" else 0.25)


def _dlt_hypotheses_by_loop(P, uv, valid, focal_px, max_error_px, w):
    """The robust DLT's pair hypotheses one view pair at a time (the reference of the batched code)."""
    n, c = valid.shape
    w = np.where(valid, np.maximum(w, 1e-3), 0.0)
    best, inl = np.full(n, -np.inf), np.zeros((n, c), bool)
    for a in range(c):
        for b in range(a + 1, c):
            idx = np.flatnonzero(valid[:, a] & valid[:, b])
            if not len(idx):
                continue
            Xp = geometry.linear_triangulation(P[[a, b]], uv[idx][:, [a, b]], np.ones((len(idx), 2)))
            ok = valid[idx] & (geometry.reprojection_px(P, Xp, uv[idx], focal_px) <= max_error_px)
            ok &= ok[:, [a]] & ok[:, [b]]
            support = np.where(ok.any(1), (w[idx] * ok).sum(1) + 1e-6 * ok.sum(1), -np.inf)
            better = support > best[idx]
            best[idx[better]], inl[idx[better]] = support[better], ok[better]
    return inl


@pytest.mark.parametrize("num_cameras, block_rows", [(3, 200_000), (12, 200_000), (12, 50)])
def test_robust_dlt_batched_hypotheses_choose_as_a_loop_over_pairs(num_cameras, block_rows, monkeypatch):
    """All view pairs' hypotheses at once (in blocks of rows) pick each point's inliers as a loop over the
    pairs in order would, ties and outliers included, and give the loop's points bit for bit."""
    rng = np.random.default_rng(num_cameras)
    P = ring_of_cameras(num_cameras)
    X = rng.uniform(-1, 1, (300, 3))
    Xc = np.einsum("cij,nj->nci", P[:, :, :3], X) + P[None, :, :, 3]
    uv = Xc[..., :2] / Xc[..., 2:3] + rng.normal(0, 0.001, (300, num_cameras, 2))
    uv[rng.random((300, num_cameras)) < 0.15] += 0.05  # gross outliers (50 px)
    valid = rng.random((300, num_cameras)) < 0.8
    w = rng.choice([0.5, 1.0], (300, num_cameras))  # equal weights: ties between pairs
    focal = np.full(num_cameras, 1000.0)
    expected = _dlt_hypotheses_by_loop(P, uv, valid, focal, 4.0, w)
    real = geometry._pair_hypothesis_blocks
    monkeypatch.setattr(geometry, "_pair_hypothesis_blocks", lambda v: real(v, max_rows=block_rows))
    est, used, _ = geometry.triangulate_dlt(P, uv, valid, focal, 4.0, weights=w, num_refinements=0)
    # no refinement: each point is the DLT on the chosen pair hypothesis' inliers
    seen = expected.sum(1) >= 2
    assert seen.sum() > 200
    ref = geometry.linear_triangulation(P, uv[seen], expected[seen].astype(float))
    finite = np.isfinite(est[seen]).all(1)
    assert finite.mean() > 0.95
    assert np.array_equal(est[seen][finite], ref[finite])
