"""Metrics on hand-computed worked examples, and RI/ARI against scikit-learn."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sklearn.metrics import adjusted_rand_score, rand_score

from pme_sfm.geometry import Similarity, camera_centers
from pme_sfm.evaluation.metrics import (PCP_LIMB_NAMES, camera_errors, clustering_scores, coco17_to_shelf14,
                             mpjpe, pcp, pooled_clustering_scores, rotation_error_deg)
from pme_sfm.skeleton import JOINT_INDEX, LAYOUTS
from pme_sfm.synth.rig import look_at

SHELF = {name: i for i, name in enumerate(LAYOUTS["SHELF15"])}


# ----------------------------------------------------------------------------- matching

def test_clustering_worked_example():
    # pred {a,b} {c,d}; truth {a,b,c} {d}. Pairs: 6; TP = 1 (ab); same-pred P = 2; same-truth T = 3.
    s = clustering_scores(np.array([0, 0, 1, 1]), np.array([0, 0, 0, 1]))
    assert s["purity"] == pytest.approx(3 / 4)
    assert s["rand_index"] == pytest.approx(3 / 6)         # agree on ab (same), ad, bd (different)
    assert s["adjusted_rand_index"] == pytest.approx(0.0)  # (1 - 2*3/6) / (2.5 - 1)
    assert s["f_score"] == pytest.approx(2 * 1 / (2 + 3))  # precision 1/2, recall 1/3
    assert s["num_samples"] == 4


def test_unmatched_samples_are_singletons():
    # Three samples of one person, two unmatched: no predicted same-pair at all.
    s = clustering_scores(np.array([0, -1, -1]), np.array([0, 0, 0]))
    assert s["rand_index"] == pytest.approx(0.0)   # (-1 as one cluster would give 1/3)
    assert s["f_score"] == pytest.approx(0.0)
    assert s["purity"] == pytest.approx(1.0)


def test_non_gt_samples_are_excluded():
    s = clustering_scores(np.array([0, 0, 1, 0]), np.array([0, 0, -1, -1]))
    assert s == {"purity": 1.0, "rand_index": 1.0, "adjusted_rand_index": 1.0, "f_score": 1.0,
                 "num_samples": 2}


def test_perfect_matching_with_relabelled_clusters():
    s = clustering_scores(np.array([7, 7, 3, 3, 5]), np.array([0, 0, 1, 1, 2]))
    assert all(s[k] == pytest.approx(1.0) for k in ("purity", "rand_index", "adjusted_rand_index", "f_score"))


@pytest.mark.parametrize("seed", range(8))
def test_rand_indices_match_sklearn(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 40))
    pred = rng.integers(-1, 5, n)
    truth = rng.integers(-1, 4, n)
    s = clustering_scores(pred, truth)
    keep = truth >= 0
    # sklearn has no "unmatched": give each unmatched sample its own label.
    pred_sk = np.where(pred < 0, 100 + np.arange(n), pred)[keep]
    assert s["rand_index"] == pytest.approx(rand_score(truth[keep], pred_sk))
    assert s["adjusted_rand_index"] == pytest.approx(adjusted_rand_score(truth[keep], pred_sk))


def test_pooled_scores_count_only_pairs_within_a_frame():
    frame_a = (np.array([0, 0, 1, 1]), np.array([0, 0, 0, 1]))   # M=6, TP=1, P=2, T=3, hits 3
    frame_b = (np.array([0, 1]), np.array([0, 1]))               # M=1, TP=0, P=0, T=0, hits 2
    s = pooled_clustering_scores([frame_a, frame_b])
    assert s["num_frames"] == 2 and s["num_samples"] == 6
    assert s["rand_index"] == pytest.approx((7 + 2 - 2 - 3) / 7)
    expected = 2 * 3 / 7
    assert s["adjusted_rand_index"] == pytest.approx((1 - expected) / (2.5 - expected))
    assert s["f_score"] == pytest.approx(2 / 5)
    assert s["purity"] == pytest.approx(5 / 6)
    # Concatenating the frames would wrongly pair samples across frames.
    concat = clustering_scores(np.r_[frame_a[0], frame_b[0]], np.r_[frame_a[1], frame_b[1]])
    assert concat["rand_index"] != pytest.approx(s["rand_index"])


def test_pooled_single_frame_equals_clustering_scores():
    rng = np.random.default_rng(3)
    pred, truth = rng.integers(-1, 4, 25), rng.integers(0, 3, 25)
    pooled = pooled_clustering_scores([(pred, truth)])
    single = clustering_scores(pred, truth)
    for key in single:
        assert pooled[key] == pytest.approx(single[key])
    assert pooled_clustering_scores([])["num_frames"] == 0


def test_clustering_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"pred.shape=\(3,\)"):
        clustering_scores(np.array([0, 1, 2]), np.array([0, 1]))
    with pytest.raises(ValueError, match="integers"):
        clustering_scores(np.array([0.5, 1.0]), np.array([0, 1]))


# ----------------------------------------------------------------------------- 3D poses

def test_mpjpe_skips_missing_joints():
    gt = np.zeros((2, 3, 3))
    pred = gt.copy()
    pred[0, 0] = [3.0, 4.0, 0.0]           # error 5
    pred[1, 2] = np.nan                     # missing in pred
    gt[1, 1] = np.nan                       # missing in GT
    assert mpjpe(pred, gt) == pytest.approx(5 / 4)
    assert np.isnan(mpjpe(np.full((1, 3), np.nan), np.zeros((1, 3))))
    with pytest.raises(ValueError, match="gt.shape"):
        mpjpe(np.zeros((2, 3)), np.zeros((3, 3)))


def _coco_person(offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A plausible standing COCO-17 person, z up, metres."""
    j = {
        "nose": (0, 0.10, 1.62), "l_eye": (0.03, 0.08, 1.66), "r_eye": (-0.03, 0.08, 1.66),
        "l_ear": (0.07, 0.0, 1.64), "r_ear": (-0.07, 0.0, 1.64),
        "l_shoulder": (0.2, 0, 1.42), "r_shoulder": (-0.2, 0, 1.42),
        "l_elbow": (0.25, 0, 1.12), "r_elbow": (-0.25, 0, 1.12),
        "l_wrist": (0.27, 0.05, 0.86), "r_wrist": (-0.27, 0.05, 0.86),
        "l_hip": (0.12, 0, 0.95), "r_hip": (-0.12, 0, 0.95),
        "l_knee": (0.12, 0.02, 0.52), "r_knee": (-0.12, 0.02, 0.52),
        "l_ankle": (0.12, 0, 0.08), "r_ankle": (-0.12, 0, 0.08),
    }
    return np.array([j[name] for name in LAYOUTS["COCO17"]], float) + np.asarray(offset)


def test_coco17_to_shelf14_rule():
    coco = np.zeros((17, 3))
    coco[:] = np.arange(17)[:, None] * [1.0, 0.0, 0.0]        # distinct limb joints
    coco[JOINT_INDEX["l_shoulder"]] = [0.2, 0, 1.4]
    coco[JOINT_INDEX["r_shoulder"]] = [-0.2, 0, 1.4]
    coco[JOINT_INDEX["nose"]] = [0.0, 0.1, 1.6]
    shelf = coco17_to_shelf14(coco)
    assert shelf.shape == (14, 3)
    for name in LAYOUTS["SHELF15"][:12]:
        np.testing.assert_allclose(shelf[SHELF[name]], coco[JOINT_INDEX[name]])
    # neck = shoulder midpoint + (nose - midpoint) / 2; top = midpoint + (nose - midpoint) * (0.75, 0.75, 1.5)
    np.testing.assert_allclose(shelf[SHELF["bottom_head"]], [0, 0.05, 1.5])
    np.testing.assert_allclose(shelf[SHELF["top_head"]], [0, 0.075, 1.7])
    y_up = coco17_to_shelf14(coco, up_axis=1)
    np.testing.assert_allclose(y_up[SHELF["top_head"]], [0, 0.15, 1.55])
    batch = coco17_to_shelf14(np.stack([coco, coco + 1.0]))
    assert batch.shape == (2, 14, 3)
    np.testing.assert_allclose(batch[1], shelf + 1.0)
    with pytest.raises(ValueError, match="17, 3"):
        coco17_to_shelf14(np.zeros((15, 3)))


def _shelf15_person(offset=(0.0, 0.0, 0.0)) -> np.ndarray:
    shelf = coco17_to_shelf14(_coco_person(offset))
    pelvis = 0.5 * (shelf[SHELF["l_hip"]] + shelf[SHELF["r_hip"]])
    return np.vstack([shelf, pelvis])


def test_pcp_gt_against_itself_is_100():
    gt = {f: {0: _shelf15_person((f * 0.1, 0, 0)), 1: _shelf15_person((2, f * 0.1, 0))} for f in range(3)}
    pred = {f: {7: people[1][:14], 3: people[0][:14]} for f, people in gt.items()}
    s = pcp(pred, gt, actors=(0, 1), pred_layout="SHELF14")
    assert s["per_actor"] == {0: 100.0, 1: 100.0}
    assert s["average"] == 100.0
    assert set(s["per_limb"]) == set(PCP_LIMB_NAMES) and len(PCP_LIMB_NAMES) == 10
    assert all(v == 100.0 for v in s["per_limb"].values())
    assert s["num_frames"] == 3 and s["recall"] == 1.0


def test_pcp_of_coco_predictions_matches_converted_gt():
    gt = {0: {0: _shelf15_person(), 1: _shelf15_person((1.5, 0, 0))}}
    pred = {0: {0: _coco_person((1.5, 0, 0)), 1: _coco_person((0.01, 0, 0))}}   # order swapped
    s = pcp(pred, gt, actors=(0, 1))
    assert s["per_actor"] == {0: 100.0, 1: 100.0}


@pytest.mark.parametrize("shift_in_limb_lengths, correct", [(0.9, True), (1.1, False)])
def test_pcp_exactly_one_limb_wrong(shift_in_limb_lengths, correct):
    gt_person = _shelf15_person()
    wrist, elbow = SHELF["l_wrist"], SHELF["l_elbow"]
    length = np.linalg.norm(gt_person[wrist] - gt_person[elbow])
    pred_person = gt_person[:14].copy()
    # Only the left lower arm ends at the wrist: its mean endpoint error is shift / 2.
    pred_person[wrist] += [shift_in_limb_lengths * length, 0, 0]
    s = pcp({0: {0: pred_person}}, {0: {0: gt_person}}, actors=(0,), pred_layout="SHELF14")
    expected = 100.0 if correct else 90.0
    assert s["per_actor"][0] == pytest.approx(expected)
    assert s["average"] == pytest.approx(expected)
    assert s["per_limb"]["l_lower_arm"] == (100.0 if correct else 0.0)
    assert all(v == 100.0 for k, v in s["per_limb"].items() if k != "l_lower_arm")
    assert s["per_limb_group"]["lower_arms"] == (100.0 if correct else 50.0)


def test_pcp_torso_uses_hip_midpoint_and_neck():
    gt_person = _shelf15_person()
    pred_person = gt_person[:14].copy()
    pred_person[SHELF["bottom_head"]] += [0, 0, 1.0]   # neck far off: torso and head wrong
    s = pcp({0: {0: pred_person}}, {0: {0: gt_person}}, actors=(0,), pred_layout="SHELF14")
    assert s["per_limb"]["torso"] == 0.0 and s["per_limb"]["head"] == 0.0
    assert s["per_actor"][0] == pytest.approx(80.0)


def test_pcp_missing_prediction_counts_as_wrong_and_absent_actor_is_skipped():
    gt = {0: {0: _shelf15_person(), 1: _shelf15_person((2, 0, 0))},
          1: {0: _shelf15_person()},                  # actor 1 absent: not scored in frame 1
          2: {0: _shelf15_person(), 1: _shelf15_person((2, 0, 0))}}
    pred = {0: {0: _coco_person(), 1: _coco_person((2, 0, 0))},
            1: {0: _coco_person()}}                   # frame 2: no predictions at all
    s = pcp(pred, gt, actors=(0, 1, 2))
    assert s["per_actor"][0] == pytest.approx(200 / 3)
    assert s["per_actor"][1] == pytest.approx(50.0)
    assert np.isnan(s["per_actor"][2])                # never in the GT
    assert s["average"] == pytest.approx((200 / 3 + 50) / 2)
    assert s["num_frames"] == 3
    assert s["recall"] == pytest.approx(3 / 5)


def test_pcp_bad_layout_raises():
    with pytest.raises(ValueError, match="layout SHELF14 expects"):
        pcp({0: {0: np.zeros((17, 3))}}, {0: {0: _shelf15_person()}}, actors=(0,), pred_layout="SHELF14")


# ----------------------------------------------------------------------------- cameras

def _look_at(center, target=(0.0, 0.0, 1.0)):
    return look_at(np.asarray(center, float), np.asarray(target, float))


def _ring(n=4, radius=4.0):
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return {f"cam{i}": _look_at([radius * np.cos(a), radius * np.sin(a), 2.0 + 0.3 * i])
            for i, a in enumerate(angles)}


def test_rotation_error_of_known_rotation():
    R = Rotation.random(random_state=0).as_matrix()
    R10 = Rotation.from_rotvec(np.radians(10) * np.array([1, 2, 2]) / 3).as_matrix()
    assert rotation_error_deg(R10 @ R, R) == pytest.approx(10.0)
    assert rotation_error_deg(R, R) == pytest.approx(0.0, abs=1e-6)


def test_camera_errors_after_similarity():
    gt = _ring(5)
    # est = GT in another world frame at half scale, camera "cam3" missing, "cam1" turned 10 deg
    # about its own optical axis (centre unchanged, so the alignment stays exact).
    to_est = Similarity(0.5, Rotation.random(random_state=1).as_matrix(), [3.0, -1.0, 2.0])
    est = {name: to_est.apply_to_camera(*pose) for name, pose in gt.items() if name != "cam3"}
    R1, t1 = est["cam1"]
    turn = Rotation.from_euler("z", 10, degrees=True).as_matrix()
    est["cam1"] = (turn @ R1, turn @ t1)
    est["stray"] = est["cam0"]
    e = camera_errors(est, gt)
    assert e["registered"] == ["cam0", "cam1", "cam2", "cam4"]
    assert e["missing"] == ["cam3"] and e["extra"] == ["stray"]
    assert e["per_camera"]["cam1"]["rotation_deg"] == pytest.approx(10.0)
    assert e["rotation_deg_max"] == pytest.approx(10.0)
    assert e["rotation_deg_median"] == pytest.approx(0.0, abs=1e-6)
    assert e["position_m_max"] == pytest.approx(0.0, abs=1e-9)
    assert e["scale"] == pytest.approx(2.0)
    assert e["scale_error_rel"] == pytest.approx(0.5)
    np.testing.assert_allclose(e["similarity"].compose(to_est).matrix, np.hstack([np.eye(3), np.zeros((3, 1))]),
                               atol=1e-9)


def test_camera_errors_without_alignment():
    gt = _ring(4)
    est = dict(gt)
    R, t = gt["cam2"]
    center = camera_centers({"c": (R, t)})["c"] + [0.0, 0.1, 0.0]
    est["cam2"] = (R, -R @ center)                     # moved 0.1 m, same orientation
    e = camera_errors(est, gt, align="none")
    centers = np.array(list(camera_centers(gt).values()))
    size = max(np.linalg.norm(a - b) for a in centers for b in centers)
    assert e["scene_size_m"] == pytest.approx(size)
    assert e["per_camera"]["cam2"]["position_m"] == pytest.approx(0.1)
    assert e["position_m_max"] == pytest.approx(0.1)
    assert e["position_rel_max"] == pytest.approx(0.1 / size)
    assert e["position_m_median"] == pytest.approx(0.0, abs=1e-12)
    assert e["rotation_deg_max"] == pytest.approx(0.0, abs=1e-6)
    assert e["scale"] == 1.0 and e["scale_error_rel"] == 0.0


def test_camera_errors_collinear_centres_need_points():
    gt = {f"cam{i}": _look_at([x, -5.0, 2.0]) for i, x in enumerate([-2.0, 0.0, 2.0])}
    to_est = Similarity(1.3, Rotation.random(random_state=2).as_matrix(), [0.5, 0.5, 0.5])
    est = {name: to_est.apply_to_camera(*pose) for name, pose in gt.items()}
    with pytest.raises(ValueError, match="points_est"):
        camera_errors(est, gt)
    points_gt = np.random.default_rng(0).uniform(-1, 1, (30, 3)) + [0, 0, 1]
    points_gt[0] = np.nan                              # dropped, not fatal
    e = camera_errors(est, gt, points_est=to_est.apply(points_gt), points_gt=points_gt)
    assert e["rotation_deg_max"] == pytest.approx(0.0, abs=1e-5)
    assert e["position_m_max"] == pytest.approx(0.0, abs=1e-9)
    assert e["scale"] == pytest.approx(1 / 1.3)


def test_camera_errors_bad_arguments_raise():
    gt = _ring(4)
    with pytest.raises(ValueError, match="align"):
        camera_errors(gt, gt, align="rigid")
    with pytest.raises(ValueError, match="both"):
        camera_errors(gt, gt, points_est=np.zeros((4, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        camera_errors({k: gt[k] for k in ("cam0", "cam1")}, gt)


# ----------------------------------------------------------------------------- real data (Shelf)

def _shelf_dir():
    from conftest import shared_path

    return shared_path("data", "shelf")


def test_shelf_gt_scores_itself_and_perturbations():
    from pme_sfm.datasets.shelf import read_gt

    gt = read_gt(_shelf_dir() / "gt_4da.txt")
    s = pcp(gt, gt, pred_layout="SHELF15")
    assert s["average"] == 100.0 and s["num_frames"] > 250
    # Moving every predicted joint 0.15 m sideways makes both endpoint errors 0.15 m, so exactly
    # the limbs of GT length >= 0.3 m stay correct (alpha = 0.5).
    shifted = {f: {a: j + [0.15, 0, 0] for a, j in people.items()} for f, people in gt.items()}
    s = pcp(shifted, gt, pred_layout="SHELF15")
    limbs = {"r_lower_leg": ("r_ankle", "r_knee"), "l_upper_arm": ("l_shoulder", "l_elbow"),
             "head": ("bottom_head", "top_head")}
    for limb, (a, b) in limbs.items():
        lengths = [np.linalg.norm(p[actor][SHELF[a]] - p[actor][SHELF[b]])
                   for p in gt.values() for actor in (0, 1, 2) if actor in p]
        assert s["per_limb"][limb] == pytest.approx(100.0 * np.mean(np.array(lengths) >= 0.3))
    torso = [np.linalg.norm(0.5 * (p[a][SHELF["r_hip"]] + p[a][SHELF["l_hip"]]) - p[a][SHELF["bottom_head"]])
             for p in gt.values() for a in (0, 1, 2) if a in p]
    assert s["per_limb"]["torso"] == pytest.approx(100.0 * np.mean(np.array(torso) >= 0.3))
    assert s["per_limb"]["r_lower_leg"] > 90.0 and s["per_limb"]["head"] < 50.0


def test_shelf_cameras_through_a_similarity():
    from pme_sfm.datasets.shelf import read_calibration

    gt = read_calibration(_shelf_dir() / "calibration_4da.json").cam_from_world
    to_est = Similarity(0.37, Rotation.random(random_state=4).as_matrix(), [10.0, 0.0, -3.0])
    est = {name: to_est.apply_to_camera(*pose) for name, pose in gt.items()}
    e = camera_errors(est, gt)
    # The file's rotations are orthonormal to ~1e-6 only, hence ~1e-4 deg.
    assert e["rotation_deg_max"] < 1e-3 and e["position_m_max"] < 1e-4
    assert e["scale"] == pytest.approx(1 / 0.37, rel=1e-5)
    assert 5.0 < e["scene_size_m"] < 10.0


def test_pcp_unknown_gt_joint_count_raises():
    with pytest.raises(ValueError, match="expected 14"):
        pcp({}, {0: {0: np.zeros((19, 3))}}, actors=(0,))
