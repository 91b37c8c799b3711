"""Appearance-free cross-view matching: epipolar geometry from tracklets, then grouping."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from pme_sfm.matching.geometric import (GeometricMatching, TrackletPairGeometry, default_conf,
                                        epipolar_cost, estimate_pair_geometries, group_frame,
                                        match_by_geometry)
from pme_sfm.scene import Camera, PoseFrame
from pme_sfm.synth.rig import look_at

SHARED = Path(os.environ.get("PME_SFM_SHARED", Path(__file__).resolve().parents[2] / "shared"))

# A standing person in COCO-17, metres, facing +y, z up.
TEMPLATE = np.array([
    [0, 0.08, 1.62], [-0.03, 0.07, 1.66], [0.03, 0.07, 1.66], [-0.07, 0.0, 1.63], [0.07, 0.0, 1.63],
    [-0.19, 0, 1.43], [0.19, 0, 1.43], [-0.24, 0, 1.15], [0.24, 0, 1.15], [-0.25, 0.05, 0.88],
    [0.25, 0.05, 0.88], [-0.11, 0, 0.93], [0.11, 0, 0.93], [-0.11, 0.02, 0.5], [0.11, 0.02, 0.5],
    [-0.11, 0, 0.07], [0.11, 0, 0.07]])


def synthetic_scene(num_people=3, num_frames=60, noise_px=1.0, seed=0):
    """4 cameras around a 4 x 4 m area, people walking smooth random paths.

    Returns cameras, poses (file order shuffled per frame, some views dropped),
    truth {(cam, frame): person per entry}, cam_from_world.
    """
    rng = np.random.default_rng(seed)
    cameras, extr = {}, {}
    for k, angle in enumerate(np.radians([10, 95, 185, 280])):
        name = f"cam{k}"
        cameras[name] = Camera(name, "PINHOLE", 1000, 800, [900.0 + 30 * k, 900.0 + 30 * k, 500, 400])
        extr[name] = look_at(np.array([6 * np.cos(angle), 6 * np.sin(angle), 2.5]), np.array([0, 0, 1.0]))
    starts = rng.uniform(-1.5, 1.5, (num_people, 2))
    velocity = rng.normal(0, 0.04, (num_people, 2))
    poses = {c: {} for c in cameras}
    truth = {}
    for f in range(num_frames):
        people = []
        for p in range(num_people):
            pos = starts[p] + velocity[p] * f + 0.3 * np.sin(0.1 * f + p) * np.array([1, -1])
            yaw = 0.05 * f + 2 * p
            Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
            body = TEMPLATE @ Rz.T + [pos[0], pos[1], 0]
            body[9:11] += 0.1 * np.sin(0.3 * f + p)  # swinging wrists
            people.append(body)
        for cam, camera in cameras.items():
            R, t = extr[cam]
            visible = [p for p in range(num_people) if rng.random() > 0.05]
            order = rng.permutation(visible)
            kps = np.zeros((len(order), 17, 3))
            for i, p in enumerate(order):
                px = camera.project(people[p] @ R.T + t) + rng.normal(0, noise_px, (17, 2))
                kps[i, :, :2], kps[i, :, 2] = px, 0.9
                kps[i, rng.random(17) < 0.1, 2] = 0.0  # missed joints
            poses[cam][f] = PoseFrame(kps)
            truth[(cam, f)] = np.array(order, dtype=int)
    return cameras, poses, truth, extr


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene()


def relative_pose(extr, a, b):
    (Ra, ta), (Rb, tb) = extr[a], extr[b]
    R = Rb @ Ra.T
    t = tb - R @ ta
    return R, t / np.linalg.norm(t)


def rotation_error_deg(R1, R2):
    return float(np.degrees(np.arccos(np.clip((np.trace(R1.T @ R2) - 1) / 2, -1, 1))))


def pairwise_f1(ids, truth):
    tp = fp = fn = 0
    for f in sorted({f for _, f in truth}):
        keys = [k for k in sorted(truth) if k[1] == f]
        pred = np.concatenate([ids[k] for k in keys])
        true = np.concatenate([truth[k] for k in keys])
        iu = np.triu_indices(len(pred), 1)
        same_t = (true[:, None] == true[None])[iu]
        same_p = ((pred[:, None] == pred[None]) & (pred[:, None] >= 0))[iu]
        tp += (same_t & same_p).sum()
        fp += (~same_t & same_p).sum()
        fn += (same_t & ~same_p).sum()
    return 2 * tp / max(2 * tp + fp + fn, 1)


@pytest.mark.slow
def test_pair_geometries_recover_relative_poses(scene):
    cameras, poses, truth, extr = scene
    geoms = estimate_pair_geometries(cameras, poses)
    assert len(geoms) == 6  # every pair of the 4 cameras
    for (a, b), g in geoms.items():
        R, t = relative_pose(extr, a, b)
        assert rotation_error_deg(R, g.R) < 1.5, (a, b)
        assert np.degrees(np.arccos(min(abs(float(t @ g.t)), 1.0))) < 3.0, (a, b)
        assert g.num_inlier_pairs >= 2 and 0 < g.inlier_ratio <= 1


def test_pair_geometries_from_labels(scene):
    cameras, poses, truth, extr = scene
    geoms = estimate_pair_geometries(cameras, poses, labels=truth)
    assert len(geoms) == 6
    for (a, b), g in geoms.items():
        assert rotation_error_deg(relative_pose(extr, a, b)[0], g.R) < 1.0
        assert g.num_inlier_pairs == 3  # one labelled "pair" per person


def test_epipolar_cost_small_for_true_pairs_large_for_wrong(scene):
    cameras, poses, truth, extr = scene
    # the exact geometry, so this checks the cost itself
    R, t = relative_pose(extr, "cam0", "cam1")
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    geom = TrackletPairGeometry(E=tx @ R, R=R, t=t, num_inliers=0, inlier_ratio=1.0)
    same, other = [], []
    for f in range(0, 60, 3):
        cost = epipolar_cost(cameras["cam0"], poses["cam0"][f].keypoints, cameras["cam1"],
                             poses["cam1"][f].keypoints, geom)
        assert cost.shape == (len(poses["cam0"][f]), len(poses["cam1"][f]))
        ta, tb = truth[("cam0", f)], truth[("cam1", f)]
        for i, j in np.ndindex(cost.shape):
            (same if ta[i] == tb[j] else other).append(cost[i, j])
    assert np.max(same) < 4.0  # 1 px noise
    assert np.median(other) > 30.0
    # no shared joints -> inf
    empty = np.zeros((1, 17, 3))
    assert np.isinf(epipolar_cost(cameras["cam0"], empty, cameras["cam1"],
                                  poses["cam1"][0].keypoints, geom)).all()


@pytest.mark.slow
def test_match_by_geometry_recovers_identities(scene):
    cameras, poses, truth, extr = scene
    result = match_by_geometry(cameras, poses)
    assert isinstance(result, GeometricMatching)
    assert set(result.ids) == set(truth)
    assert all(len(result.ids[k]) == len(truth[k]) for k in truth)
    assert pairwise_f1(result.ids, truth) > 0.98
    # one id per person over the whole sequence
    pred_of_person = {}
    for k in truth:
        for p, i in zip(truth[k], result.ids[k]):
            if i >= 0:
                pred_of_person.setdefault(int(p), []).append(int(i))
    for p, ids in pred_of_person.items():
        values, counts = np.unique(ids, return_counts=True)
        assert counts.max() / counts.sum() > 0.97, (p, values, counts)
    assert result.info["num_camera_pairs_with_geometry"] == 6


def test_group_frame_source_constraint_and_cycle_consistency():
    inf = np.inf
    nodes = [("a", 0), ("b", 0), ("c", 0), ("a", 1)]
    # a0-b0 and b0-c0 agree, but a0-c0 does not: no group of all three
    cost = np.array([[inf, 2.0, 90.0, inf],
                     [2.0, inf, 3.0, 5.0],
                     [90.0, 3.0, inf, 4.0],
                     [inf, 5.0, 4.0, inf]])
    groups = group_frame(nodes, cost, match_threshold_px=20.0, link_threshold_px=40.0)
    assert groups == [[0, 1]] or sorted(map(sorted, groups)) == [[0, 1], [2, 3]]
    for g in groups:
        cams = [nodes[i][0] for i in g]
        assert len(cams) == len(set(cams)) >= 2


def test_unknown_option_raises(scene):
    cameras, poses, _, _ = scene
    with pytest.raises(ValueError, match="geometric matching: unknown option"):
        match_by_geometry(cameras, poses, config={"match_threshold": 3})
    assert "match_threshold_px" in default_conf
    with pytest.raises(ValueError, match="no intrinsics"):
        match_by_geometry({k: v for k, v in cameras.items() if k != "cam3"}, poses)


@pytest.mark.slow
def test_shelf_keypoints_only_high_f_score(tmp_path):
    shelf = SHARED / "data" / "shelf"
    if not (shelf / "openpose").is_dir():
        pytest.skip(f"real data not available: {shelf} is missing (set PME_SFM_SHARED)")
    from pme_sfm.datasets.shelf import convert
    from pme_sfm.evaluation.metrics import pooled_clustering_scores
    from pme_sfm.scene import load_scene, read_gt

    root = convert(shelf, tmp_path / "shelf")
    scene, gt = load_scene(root), read_gt(root)
    frames = range(0, 150)
    poses = {c: {f: per[f] for f in frames if f in per} for c, per in scene.poses.items()}
    result = match_by_geometry(scene.cameras, poses)  # intrinsics and keypoints only
    scores = pooled_clustering_scores(
        (np.concatenate([result.ids[(c, f)] for c in poses]),
         np.concatenate([gt.identities[(c, f)] for c in poses])) for f in frames)
    assert scores["f_score"] >= 0.95, scores


def test_camera_graph_matches_as_well_as_every_pair(synth_scene):
    """With many cameras a spanning set of strong pairs (pair_graph_degree) is enough to match the people."""
    from pme_sfm.evaluation.metrics import pooled_clustering_scores
    from pme_sfm.scene import load_scene, read_gt

    root = synth_scene("default", num_frames=30, num_cameras=10, features=False)
    scene, gt = load_scene(root), read_gt(root)
    scores, pairs = {}, {}
    for degree in (None, 3):
        result = match_by_geometry(scene.cameras, scene.poses, config={"pair_graph_degree": degree})
        scores[degree] = pooled_clustering_scores(
            (np.concatenate([result.ids[(c, f)] for c in scene.camera_names]),
             np.concatenate([gt.identities[(c, f)] for c in scene.camera_names])) for f in scene.frames)["f_score"]
        pairs[degree] = result.info["num_camera_pairs_with_geometry"]
    assert pairs[3] <= 0.6 * pairs[None], pairs  # of the 45 pairs of 10 cameras
    assert scores[3] >= scores[None] - 0.02 and scores[3] >= 0.9, (scores, pairs)


def test_labelled_geometries_are_kept_from_the_previous_round_when_unchanged(scene):
    cameras, poses, truth, extr = scene
    first = estimate_pair_geometries(cameras, poses, labels=truth)
    again = estimate_pair_geometries(cameras, poses, labels=truth, previous=first)
    assert all(again[p] is first[p] for p in first)  # same matches: same geometry, nothing re-estimated
    fewer = {k: np.where(np.arange(len(v)) == 0, -1, v) if k[1] % 2 else v for k, v in truth.items()}
    refined = estimate_pair_geometries(cameras, poses, labels=fewer, previous=first)
    fresh = estimate_pair_geometries(cameras, poses, labels=fewer)
    assert set(refined) == set(fresh) == set(first)
    for (a, b), g in refined.items():
        R_true, _ = relative_pose(extr, a, b)
        assert rotation_error_deg(g.R, R_true) <= rotation_error_deg(fresh[(a, b)].R, R_true) + 0.2


def test_short_recording_matches_with_the_defaults(tmp_path):
    """A real dome (CMU Panoptic HD cameras), 3 people, 2 frames: the defaults suit a 2-frame recording."""
    from pme_sfm.datasets import convert
    from pme_sfm.evaluation.metrics import pooled_clustering_scores
    from pme_sfm.scene import load_scene, read_gt

    src = SHARED / "data" / "panoptic" / "160906_band1"
    if not src.is_dir():
        pytest.skip(f"real data not available: {src} is missing (set PME_SFM_SHARED)")
    root = convert.main("panoptic", src, tmp_path / "dome", {"num_cameras": 12, "noise_px": 2.0})
    scene, gt = load_scene(root), read_gt(root)
    result = match_by_geometry(scene.cameras, scene.poses)
    ids = np.concatenate([v for v in result.ids.values()])
    assert (ids >= 0).mean() > 0.9 and len(np.unique(ids[ids >= 0])) == 3
    score = pooled_clustering_scores(
        (np.concatenate([result.ids[(c, f)] for c in scene.camera_names]),
         np.concatenate([gt.identities[(c, f)] for c in scene.camera_names])) for f in scene.frames)
    assert score["f_score"] >= 0.95, score
    with pytest.raises(ValueError, match="min_common_frames"):
        match_by_geometry(scene.cameras, scene.poses, config={"min_common_frames": 1})


def test_pair_geometries_in_threads_are_the_sequential_ones(synth_scene):
    """The camera graph's pairs estimated ahead in threads: the same pairs and geometries, bit for bit,
    as one thread (the graph's choices depend on the earlier pairs' results)."""
    from pme_sfm.scene import load_scene

    scene = load_scene(synth_scene("default", num_frames=30, num_cameras=10, features=False))
    results = {}
    for threads in (1, 2, 3):
        geoms = estimate_pair_geometries(scene.cameras, scene.poses, config={"pair_graph_degree": 3,
                                                                               "threads": threads})
        results[threads] = {pair: (g.E, g.num_inliers) for pair, g in geoms.items()}
    assert 9 <= len(results[1]) < 45  # a spanning set, not all 45 pairs
    for threads in (2, 3):
        assert results[threads].keys() == results[1].keys()
        for pair, (E, n) in results[1].items():
            assert np.array_equal(results[threads][pair][0], E) and results[threads][pair][1] == n
