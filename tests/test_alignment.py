"""Similarity fitting (Umeyama, RANSAC), its transforms of points and camera poses."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pme_sfm.alignment import fit_similarity, fit_similarity_ransac, line_spread
from pme_sfm.geometry import Similarity, camera_centers


def _random_similarity(seed: int) -> Similarity:
    rng = np.random.default_rng(seed)
    return Similarity(rng.uniform(0.2, 5.0), Rotation.random(random_state=seed).as_matrix(),
                      rng.normal(0, 10, 3))


def _angle_deg(R_a, R_b) -> float:
    return float(np.degrees(Rotation.from_matrix(R_a @ R_b.T).magnitude()))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_exact_similarity(seed):
    true = _random_similarity(seed)
    src = np.random.default_rng(seed + 10).normal(0, 2, (10, 3))
    sim = fit_similarity(src, true.apply(src))
    np.testing.assert_allclose(sim.scale, true.scale, rtol=1e-10)
    np.testing.assert_allclose(sim.R, true.R, atol=1e-10)
    np.testing.assert_allclose(sim.t, true.t, atol=1e-9)


def test_recovers_similarity_under_noise():
    true = _random_similarity(3)
    rng = np.random.default_rng(4)
    src = rng.uniform(-5, 5, (200, 3))
    dst = true.apply(src) + rng.normal(0, 0.01, (200, 3))
    sim = fit_similarity(src, dst)
    assert abs(sim.scale / true.scale - 1) < 1e-3
    assert _angle_deg(sim.R, true.R) < 0.05
    residual = np.linalg.norm(sim.apply(src) - dst, axis=1)
    assert np.sqrt(np.mean(residual ** 2)) < 0.02   # ~ sqrt(3) * noise sigma


def test_rigid_fit_keeps_unit_scale():
    true = _random_similarity(5)
    src = np.random.default_rng(6).normal(0, 1, (8, 3))
    rigid = fit_similarity(src, true.apply(src), with_scale=False)
    assert rigid.scale == 1.0
    np.testing.assert_allclose(rigid.R, true.R, atol=1e-9)


def test_mirrored_points_still_give_a_rotation():
    src = np.random.default_rng(7).normal(0, 1, (20, 3))
    dst = src * np.array([1.0, 1.0, -1.0])    # a reflection: no rotation fits exactly
    sim = fit_similarity(src, dst)
    assert np.isclose(np.linalg.det(sim.R), 1.0)
    np.testing.assert_allclose(sim.R @ sim.R.T, np.eye(3), atol=1e-12)


def test_coplanar_points_are_enough():
    true = _random_similarity(8)
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [1, 1, 0]], float)
    sim = fit_similarity(src, true.apply(src))
    np.testing.assert_allclose(sim.R, true.R, atol=1e-9)


@pytest.mark.parametrize("src, dst, message", [
    (np.zeros((4, 2)), np.zeros((4, 2)), "src.shape=(4, 2)"),
    (np.zeros((4, 3)), np.zeros((5, 3)), "dst.shape=(5, 3)"),
    (np.eye(3)[:2], np.eye(3)[:2], "at least 3"),
    (np.outer(np.arange(5.0), [1, 2, 3]), np.random.default_rng(0).normal(size=(5, 3)), "collinear"),
    (np.random.default_rng(0).normal(size=(5, 3)), np.ones((5, 3)), "collinear or coincident"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, 1, np.nan]]), np.eye(3), "finite"),
])
def test_bad_inputs_raise(src, dst, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        fit_similarity(src, dst)


def test_line_spread():
    assert line_spread(np.outer(np.arange(4.0), [0, 0, 1])) < 1e-12
    assert line_spread(np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)) == pytest.approx(1.0)


def test_inverse_and_compose_round_trip():
    sim = _random_similarity(9)
    pts = np.random.default_rng(10).normal(size=(2, 5, 3))
    np.testing.assert_allclose(sim.inverse().apply(sim.apply(pts)), pts, atol=1e-10)
    ident = sim.compose(sim.inverse())
    assert ident.scale == pytest.approx(1.0)
    np.testing.assert_allclose(ident.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.t, 0, atol=1e-10)


def test_apply_to_camera_moves_centre_and_keeps_projections():
    sim = _random_similarity(11)
    R_cw = Rotation.random(random_state=12).as_matrix()
    t_cw = np.array([0.3, -0.2, 4.0])
    R_new, t_new = sim.apply_to_camera(R_cw, t_cw)
    np.testing.assert_allclose(R_new @ R_new.T, np.eye(3), atol=1e-12)
    centre = camera_centers({"c": (R_cw, t_cw)})["c"]
    centre_new = camera_centers({"c": (R_new, t_new)})["c"]
    np.testing.assert_allclose(centre_new, sim.apply(centre), atol=1e-9)
    # A world point seen by the camera is seen along the same ray after moving both.
    X = np.array([0.5, 1.0, 2.0])
    x_old = R_cw @ X + t_cw
    x_new = R_new @ sim.apply(X) + t_new
    np.testing.assert_allclose(x_new, sim.scale * x_old, atol=1e-9)


def test_camera_centers():
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    centers = camera_centers({"a": (np.eye(3), [1.0, 2.0, 3.0]), "b": (R, np.array([1.0, 0.0, 0.0]))})
    np.testing.assert_allclose(centers["a"], [-1, -2, -3])
    np.testing.assert_allclose(centers["b"], -R.T @ [1, 0, 0])
    np.testing.assert_allclose(centers["b"], [0, 1, 0], atol=1e-12)


def test_ransac_ignores_outliers():
    true = _random_similarity(13)
    rng = np.random.default_rng(14)
    src = rng.uniform(-3, 3, (60, 3))
    dst = true.apply(src) + rng.normal(0, 0.005, src.shape)
    outliers = rng.choice(60, 20, replace=False)
    dst[outliers] += rng.uniform(1, 5, (20, 3)) * rng.choice([-1, 1], (20, 3))
    sim, inliers = fit_similarity_ransac(src, dst, max_error=0.05, num_iterations=200)
    expected = np.ones(60, bool)
    expected[outliers] = False
    np.testing.assert_array_equal(inliers, expected)
    assert abs(sim.scale / true.scale - 1) < 1e-3
    assert _angle_deg(sim.R, true.R) < 0.1
    # The plain least-squares fit is pulled away by the same outliers.
    assert _angle_deg(fit_similarity(src, dst).R, true.R) > 1.0
    # Deterministic for a fixed random_state.
    sim2, inliers2 = fit_similarity_ransac(src, dst, max_error=0.05, num_iterations=200)
    np.testing.assert_array_equal(inliers2, inliers)
    np.testing.assert_allclose(sim2.matrix, sim.matrix)


def test_ransac_bad_threshold_raises():
    src = np.random.default_rng(0).normal(size=(5, 3))
    with pytest.raises(ValueError, match="max_error"):
        fit_similarity_ransac(src, src, max_error=0)


def test_to_pycolmap_matches():
    pytest.importorskip("pycolmap")
    sim = _random_similarity(15)
    np.testing.assert_allclose(sim.to_pycolmap().matrix(), sim.matrix, atol=1e-12)
