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
