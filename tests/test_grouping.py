"""The vectorised grouping of the geometric matching gives what the straightforward loops give.

The reference functions below are the loop versions the package used before (average linkage over
``itertools.combinations``; a median per detection pair along its tracklets), kept here as oracles.
"""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from pme_sfm.matching.geometric import NormalisedKeypoints, _config, estimate_pair_geometries, make_tracklets
from pme_sfm.matching.grouping import frame_costs, group_frame, smoothed_costs
from pme_sfm.matching.tracklet_ransac import track_maps

from test_geometric import synthetic_scene


def reference_group_frame(nodes, cost, match_threshold_px, link_threshold_px):
    clusters = [[i] for i in range(len(nodes))]
    cams = [{nodes[i][0]} for i in range(len(nodes))]
    while True:
        best, best_ij = match_threshold_px, None
        for i, j in itertools.combinations(range(len(clusters)), 2):
            if cams[i] & cams[j]:
                continue
            cross = cost[np.ix_(clusters[i], clusters[j])]
            finite = cross[np.isfinite(cross)]
            if not finite.size or finite.max() >= link_threshold_px:
                continue
            mean = float(finite.mean())
            if mean < best:
                best, best_ij = mean, (i, j)
        if best_ij is None:
            break
        i, j = best_ij
        clusters[i] = sorted(clusters[i] + clusters[j])
        cams[i] |= cams[j]
        del clusters[j], cams[j]
    return [c for c in clusters if len(c) >= 2]


def reference_smoothed(raw, cam_a, cam_b, f, owner, per_track, window):
    cost = raw[(cam_a, cam_b, f)]
    out = np.full(cost.shape, np.inf)
    for da, db in itertools.product(range(cost.shape[0]), range(cost.shape[1])):
        ma = per_track[(cam_a, owner[(cam_a, f, da)])]
        mb = per_track[(cam_b, owner[(cam_b, f, db)])]
        vals = [raw[(cam_a, cam_b, g)][ma[g], mb[g]] for g in range(f - window, f + window + 1)
                if g in ma and g in mb and (cam_a, cam_b, g) in raw]
        vals = [v for v in vals if np.isfinite(v)]
        if vals and np.isfinite(cost[da, db]):
            out[da, db] = float(np.median(vals))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_group_frame_equals_the_loop_version(seed):
    rng = np.random.default_rng(seed)
    cams = [f"c{k}" for k in range(rng.integers(2, 7))]
    nodes = [(c, d) for c in cams for d in range(rng.integers(0, 5))]
    n = len(nodes)
    # people: detections of one person cost little, others more; some links unknown
    person = rng.integers(0, 4, n)
    cost = np.where(person[:, None] == person[None], rng.uniform(0, 30, (n, n)), rng.uniform(10, 200, (n, n)))
    cost[rng.random((n, n)) < 0.2] = np.inf
    cost = np.minimum(cost, cost.T)
    same_cam = np.array([[a[0] == b[0] for b in nodes] for a in nodes], bool).reshape(n, n)
    cost[same_cam] = np.inf
    got = group_frame(nodes, cost, 40.0, 80.0)
    assert got == reference_group_frame(nodes, cost, 40.0, 80.0)
    for g in got:
        assert len({nodes[i][0] for i in g}) == len(g) >= 2


@pytest.mark.parametrize("window", [0, 2, 5])
def test_smoothed_costs_equal_the_loop_version(window):
    cameras, poses, _, _ = synthetic_scene(num_people=3, num_frames=40, seed=3)
    conf = _config({"temporal_window": window})
    tracks = make_tracklets(cameras, poses)
    owner, per_track = track_maps(tracks)
    geometries = estimate_pair_geometries(cameras, poses, tracks)
    raw = frame_costs(cameras, poses, geometries, NormalisedKeypoints(cameras, poses, conf), conf)
    got = smoothed_costs(raw, owner, window)
    assert set(got) == set(raw) and len(raw) > 100
    for (a, b, f) in raw:
        want = raw[(a, b, f)] if window == 0 else reference_smoothed(raw, a, b, f, owner, per_track, window)
        np.testing.assert_allclose(got[(a, b, f)], want, rtol=1e-12)


def test_epipolar_pair_cost_equals_the_per_pair_costs(synth_scene):
    """The stacked epipolar costs of a frame are geometric.epipolar_cost's, pair by pair, clipped and scaled."""
    from types import SimpleNamespace

    from pme_sfm.matching.frames import build_frame_samples, epipolar_pair_cost, image_diagonal_px
    from pme_sfm.matching.geometric import epipolar_cost
    from pme_sfm.matching.match_people import merge_conf
    from pme_sfm.scene import load_scene, read_gt

    root = synth_scene("default", num_frames=6, num_cameras=6)
    scene, gt = load_scene(root), read_gt(root)
    conf = merge_conf({})
    rng = np.random.default_rng(0)
    names = scene.camera_names
    # some pairs without a geometry; the E's need not be true ones for the comparison
    geometries = {(a, b): SimpleNamespace(E=rng.normal(size=(3, 3)) if k % 3 else gt_E(gt, a, b))
                  for k, (a, b) in enumerate(itertools.combinations(names, 2)) if k % 4}
    for s in build_frame_samples(scene, None, None, 5, 0.3):
        got = epipolar_pair_cost(scene, s, geometries, conf)
        want = np.full_like(got, np.nan)
        for (a, b), geo in geometries.items():
            ia = [i for i, (c, _) in enumerate(s.keys) if c == a]
            ib = [i for i, (c, _) in enumerate(s.keys) if c == b]
            if not ia or not ib:
                continue
            d = epipolar_cost(scene.cameras[a], scene.poses[a][s.frame].keypoints[[s.keys[i][1] for i in ia]],
                              scene.cameras[b], scene.poses[b][s.frame].keypoints[[s.keys[i][1] for i in ib]], geo)
            scale = conf["epipolar_scale_frac"] * 0.5 * (image_diagonal_px(scene.cameras[a])
                                                         + image_diagonal_px(scene.cameras[b]))
            d = np.minimum(d / scale, conf["epipolar_max_cost"])
            d[~np.isfinite(d)] = conf["epipolar_max_cost"]
            want[np.ix_(ia, ib)] = d
            want[np.ix_(ib, ia)] = d.T
        np.testing.assert_allclose(got, want, rtol=1e-12, equal_nan=True)


def gt_E(gt, a, b):
    from pme_sfm.geometry import skew

    (Ra, ta), (Rb, tb) = gt.cam_from_world[a], gt.cam_from_world[b]
    R = Rb @ Ra.T
    return skew(tb - R @ ta) @ R
