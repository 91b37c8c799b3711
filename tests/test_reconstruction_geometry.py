"""Unit tests of the reconstruction's geometry: keys, correspondences, robust DLT, scale, frames."""
from __future__ import annotations

import numpy as np
import pytest

from pme_sfm import skeleton
from pme_sfm.reconstruction import correspondences, mapping, scale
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


def test_robust_dlt_drops_an_outlier_view():
    rng = np.random.default_rng(1)
    poses = []
    for k in range(4):
        a = 2 * np.pi * k / 4
        C = np.array([4 * np.cos(a), 4 * np.sin(a), 1.5])
        z = -C / np.linalg.norm(C)
        x = np.cross(z, [0, 0, 1.0]); x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses.append(np.c_[R, -R @ C])
    P = np.stack(poses)
    X = rng.uniform(-1, 1, (50, 3))
    Xc = np.einsum("cij,nj->nci", P[:, :, :3], X) + P[None, :, :, 3]
    uv = Xc[..., :2] / Xc[..., 2:3]
    uv[:10, 2] += 0.05  # 50 px at f = 1000 in view 2
    valid = np.ones((50, 4), bool)
    est, used, err = mapping.triangulate_dlt(P, uv, valid, np.full(4, 1000.0), max_error_px=4.0)
    np.testing.assert_allclose(est, X, atol=1e-6)
    assert not used[:10, 2].any() and used[10:].all()
    # two views only, one corrupt: cannot be told apart, so the point is rejected
    valid2 = np.zeros_like(valid); valid2[:, [1, 2]] = True
    est2, _, _ = mapping.triangulate_dlt(P, uv, valid2, np.full(4, 1000.0), max_error_px=4.0)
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
    R_new, t_new = sim.cam_from_new(R, t)
    np.testing.assert_allclose(R_new, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(t_new, 0, atol=1e-12)
    with pytest.raises(ValueError, match="lower legs"):
        scale.scale_from_lower_legs({0: {0: np.full((17, 3), np.nan)}})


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
    est, used, err = mapping.triangulate_dlt(P, uv, valid, np.full(5, 1000.0), max_error_px=4.0,
                                             weights=scores)
    np.testing.assert_allclose(est, X, atol=1e-9)
    assert used.tolist() == [[True, False, True, False, False]]
    # equal scores: a tie between pairs; still one of the self-consistent pairs, never a blend
    est_eq, used_eq, _ = mapping.triangulate_dlt(P, uv, valid, np.full(5, 1000.0), max_error_px=4.0)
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
    allk, X, used, _ = mapping.triangulate_keys(obs, cams, poses, 4.0, 1.0)
    lw, rw = skeleton.JOINT_INDEX["l_wrist"], skeleton.JOINT_INDEX["r_wrist"]
    keys = correspondences.unpack_keys(allk)
    assert not used[keys[:, 2] == lw, names.index("c2")].any()  # the swapped view is an outlier
    ok = np.isfinite(X).all(1)
    fixed, counts = mapping.fix_left_right_swaps(obs, cams, poses, dict(zip(allk[ok], X[ok])), 4.0)
    assert counts == {"c0": 0, "c1": 0, "c2": 6, "c3": 0}  # both wrists in 3 frames
    row = np.flatnonzero((fixed.keys["c2"][:, 0] == 1) & (fixed.keys["c2"][:, 2] == lw))[0]
    R, t = poses["c2"]
    np.testing.assert_allclose(fixed.xy["c2"][row], cams["c2"].project((J[lw] @ R.T + t)[None])[0], atol=1e-6)
    assert (np.diff(correspondences.pack_keys(fixed.keys["c2"])) > 0).all()  # still sorted, unique
    # after relabelling, every view agrees
    _, X2, used2, _ = mapping.triangulate_keys(fixed, cams, poses, 4.0, 1.0)
    assert used2.all()
    np.testing.assert_allclose(X2.reshape(3, 17, 3), np.broadcast_to(J, (3, 17, 3)), atol=1e-6)


def test_no_swap_no_relabelling():
    names, cams, poses = _ring_cameras(4)
    _, obs = _person_scene(names, cams, poses, swap_view=None)
    allk, X, _, _ = mapping.triangulate_keys(obs, cams, poses, 4.0, 1.0)
    fixed, counts = mapping.fix_left_right_swaps(obs, cams, poses, dict(zip(allk, X)), 4.0)
    assert sum(counts.values()) == 0
    for c in names:
        np.testing.assert_array_equal(fixed.keys[c], obs.keys[c])
        np.testing.assert_array_equal(fixed.xy[c], obs.xy[c])
