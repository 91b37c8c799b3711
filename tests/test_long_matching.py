"""Long recordings, matching: the lean paths of `match` (one re-ID feature per track, the joints normalised
once for every geometry round, the vectorised tracking costs and tracklet votes, the rounds that keep the
labels of frames whose costs did not move) give what the code they replaced gave. The replaced code is kept
here as the reference. Speed is the benchmark's (tools/bench_scale.py), not the tests'."""
from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from pme_sfm.matching import frames as matching_frames
from pme_sfm.matching import identities, match_people, tracking
from pme_sfm.matching.track_features import detection_track_features, l2_normalize, pool_track_features, \
    track_feature_table
from pme_sfm.scene import load_scene, read_gt

NUM_FRAMES = 40


@pytest.fixture(scope="module")
def scene_dir(synth_scene):
    return synth_scene("default", num_frames=NUM_FRAMES)


@pytest.fixture(scope="module")
def scene(scene_dir):
    return load_scene(scene_dir)


@pytest.fixture(scope="module")
def short_tracks(scene):
    return [t for ts in matching_frames.build_tracks(scene, [10])[0].values() for t in ts]


# ----------------------------------------------------------------------------- the replaced code

def _detection_track_features_before(poses, tracks, method):
    """``detection_track_features`` as it was: a copy of every detection's feature, all tracks stacked at once."""
    out = {(cam, f): l2_normalize(pf.features).copy()
           for cam, frames in poses.items() for f, pf in frames.items()
           if pf.features is not None and len(pf)}
    if method == "none" or not tracks:
        return out
    tracks = [t for t in tracks if all((t.camera, f) in out for f in t.frames)]
    length = max(len(t) for t in tracks)
    dim = next(iter(out.values())).shape[1]
    stacked = np.zeros((len(tracks), length, dim))
    mask = np.zeros((len(tracks), length), dtype=bool)
    for n, t in enumerate(tracks):
        for s, (f, d) in enumerate(zip(t.frames, t.detections)):
            stacked[n, s] = out[(t.camera, f)][d]
        mask[n, :len(t)] = True
    pooled = pool_track_features(stacked, mask, method)
    for n, t in enumerate(tracks):
        for f, d in zip(t.frames, t.detections):
            out[(t.camera, f)][d] = pooled[n]
    return out


def _person_boxes_before(keypoints, min_score):
    boxes = np.full((len(keypoints), 4), np.nan)
    for p, kp in enumerate(np.asarray(keypoints, float)):
        seen = kp[:, 2] > min_score
        if seen.any():
            xy = kp[seen, :2]
            boxes[p] = (*xy.min(0), *xy.max(0))
    return boxes


def _tracklet_votes_before(labels, tracklets, groups):
    votes, matched_both = defaultdict(int), defaultdict(int)
    for f in sorted(labels):
        lab, trk, grp = np.asarray(labels[f]), np.asarray(tracklets[f]), np.asarray(groups[f])
        m = np.flatnonzero((lab >= 0) & (trk >= 0))
        for a_i, a in enumerate(m):
            for b in m[a_i + 1:]:
                if grp[a] == grp[b]:
                    continue
                key = (min(trk[a], trk[b]), max(trk[a], trk[b]))
                matched_both[key] += 1
                votes[key] += int(lab[a] == lab[b])
    return dict(votes), dict(matched_both)


def _collect_correspondences_before(cam_a, cam_b, norm, conf, detection_pairs):
    """``tracklet_ransac._collect``'s stacking as it was: one correspondence set per (frame, det_a, det_b)."""
    xa, xb, group, group_pair, pair_groups, slices, pairs, frames = [], [], [], [], [], [], [], []
    n = g = 0
    for pid, triples in enumerate(detection_pairs):
        start, n_groups = n, 0
        for f, da, db in triples:
            (pa, sa), (pb, sb) = norm[(cam_a, f)], norm[(cam_b, f)]
            both = sa[da] & sb[db]
            k = int(both.sum())
            if k < conf["min_common_joints"]:
                continue
            xa.append(pa[da][both]); xb.append(pb[db][both])
            group.append(np.full(k, g)); group_pair.append(len(pairs)); frames.append(f)
            g += 1; n += k; n_groups += 1
        if n_groups:
            slices.append(slice(start, n)); pairs.append(pid); pair_groups.append(n_groups)
    return (np.concatenate(xa), np.concatenate(xb), np.concatenate(group), np.array(group_pair),
            np.array(pair_groups), slices, pairs, np.array(frames))


# ----------------------------------------------------------------------------- features

@pytest.mark.parametrize("method", ["max_sign_voting", "mean", "none"])
@pytest.mark.parametrize("chunk", [1, 7, 10**6])
def test_one_feature_per_track_equals_every_detections_copy(scene, short_tracks, method, chunk):
    """Every chunk size gives each detection the very feature the per-detection copies held."""
    before = _detection_track_features_before(scene.poses, short_tracks, method)
    table, rows = track_feature_table(scene.poses, short_tracks, method, chunk_tracks=chunk)
    assert rows.keys() == before.keys()
    for key, want in before.items():
        np.testing.assert_array_equal(table[rows[key]], want)
    if method != "none":  # one row per track: a tenth of the detections' rows
        assert len(table) == len(short_tracks) < sum(len(r) for r in rows.values())
    after = detection_track_features(scene.poses, short_tracks, method)
    for key, want in before.items():
        np.testing.assert_array_equal(after[key], want)


def test_frame_samples_take_their_features_from_the_table(scene, short_tracks):
    table, rows = track_feature_table(scene.poses, short_tracks)
    per_detection = detection_track_features(scene.poses, short_tracks)
    lean = matching_frames.build_frame_samples(scene, (table, rows), None, 5, 0.3)
    full = matching_frames.build_frame_samples(scene, per_detection, None, 5, 0.3)
    assert [s.keys for s in lean] == [s.keys for s in full]
    for a, b in zip(lean, full):
        assert a.feature_table is table  # shared, not copied per frame
        np.testing.assert_array_equal(a.X, b.X)


# ----------------------------------------------------------------------------- tracking and votes

def test_vectorised_person_boxes_equal_the_loop(scene):
    kps = np.concatenate([pf.keypoints for pf in scene.poses["cam0"].values() if len(pf)])
    kps[0, :, 2] = 0  # a person without any joint: NaN box
    for min_score in (0.0, 0.1, 0.9):
        np.testing.assert_array_equal(tracking.person_boxes(kps, min_score), _person_boxes_before(kps, min_score))
    assert tracking.person_boxes(np.zeros((0, 17, 3)), 0.1).shape == (0, 4)


def test_tracklet_votes_equal_the_pair_loop():
    rng = np.random.default_rng(0)
    labels, tracklets, groups = {}, {}, {}
    for f in range(50):
        n = int(rng.integers(0, 12))
        labels[f] = rng.integers(-1, 3, n)
        tracklets[f] = rng.integers(-1, 20, n)
        groups[f] = rng.integers(0, 4, n)
    votes, matched_both, _, _ = identities._tracklet_votes(labels, tracklets, groups)
    want_votes, want_both = _tracklet_votes_before(labels, tracklets, groups)
    assert dict(matched_both) == want_both and dict(votes) == want_votes


# ----------------------------------------------------------------------------- the geometry rounds

def test_costs_from_the_normalised_joints_equal_the_per_frame_normalisation(scene):
    ids, _ = match_people.match_scene(scene, match_people.merge_conf({"geometry_iterations": 0}), progress=False)
    from pme_sfm.matching import geometric
    geometries = geometric.estimate_pair_geometries(scene.cameras, scene.poses, labels=ids)
    keypoints = matching_frames.cost_keypoints(scene)
    conf = match_people.default_conf
    for s in matching_frames.build_frame_samples(scene, None, None, 5, 0.3):
        if len(s):
            np.testing.assert_array_equal(matching_frames.epipolar_pair_cost(scene, s, geometries, conf, keypoints),
                                          matching_frames.epipolar_pair_cost(scene, s, geometries, conf))


def _pooled_scores(scene_dir, ids):
    from pme_sfm.evaluation.metrics import pooled_clustering_scores

    per_frame: dict = {}
    for (cam, f), truth in read_gt(scene_dir).identities.items():
        per_frame.setdefault(f, ([], []))[0].extend(ids[(cam, f)])
        per_frame[f][1].extend(truth)
    return pooled_clustering_scores([(np.array(p), np.array(t)) for p, t in per_frame.values()])


def test_rounds_recluster_only_the_frames_whose_costs_moved(scene_dir, scene):
    """A tolerance of 0 re-clusters every frame whose costs changed at all (the same labels as re-clustering
    every frame); a tolerance above any cost change keeps the first round's labels; both match the people."""
    exact_ids, exact = match_people.match_scene(scene, match_people.merge_conf({"geometry_recluster_tol": 0}),
                                                progress=False)
    loose_ids, loose = match_people.match_scene(
        scene, match_people.merge_conf({"geometry_recluster_tol": 100}), progress=False)
    assert exact["geometry_frames_reclustered"][0] == loose["geometry_frames_reclustered"][0] > 0
    if loose["geometry_rounds"] > 1:
        assert loose["geometry_frames_reclustered"][1:] == [0] * (loose["geometry_rounds"] - 1)
    for ids in (exact_ids, loose_ids):
        assert _pooled_scores(scene_dir, ids)["f_score"] > 0.95


def test_same_costs_needs_the_same_pairs():
    a = np.array([[np.nan, 0.5], [0.5, np.nan]])
    assert match_people._same_costs(a, a.copy(), 0.0)
    assert match_people._same_costs(a, a + 0.01, 0.02) and not match_people._same_costs(a, a + 0.03, 0.02)
    b = a.copy()
    b[0, 1] = np.nan
    assert not match_people._same_costs(a, b, 100)
    assert not match_people._same_costs(a, np.full((3, 3), np.nan), 100)


@pytest.mark.parametrize("min_common_joints", [3, 12])
def test_stacked_correspondences_equal_the_per_frame_ones(scene, min_common_joints):
    """The labelled correspondences of every camera pair, stacked per person, equal the per-frame stacking."""
    from pme_sfm.matching import geometric, tracklet_ransac

    conf = {**geometric.for_recording(geometric._config({}), scene.poses), "min_common_joints": min_common_joints}
    norm = geometric.normalised_keypoints(scene.cameras, scene.poses)
    labels = read_gt(scene.root).identities
    compared = 0
    for cam_a, cam_b in [("cam0", "cam1"), ("cam2", "cam4")]:
        triples = tracklet_ransac._labelled_pairs(cam_a, cam_b, scene.poses, labels) + [[]]  # one pair without any
        corr = tracklet_ransac._collect(cam_a, cam_b, None, norm, conf, triples)
        want = _collect_correspondences_before(cam_a, cam_b, norm, conf, triples)
        got = (corr.xa, corr.xb, corr.group, corr.group_pair, corr.pair_groups, corr.pair_slices, corr.pairs,
               corr.group_frame)
        for a, b in zip(got, want):
            if isinstance(b, np.ndarray):
                assert a.dtype == b.dtype
                np.testing.assert_array_equal(a, b)
            else:
                assert a == b
        compared += len(corr.xa)
    assert compared > 300  # a few hundred correspondences at least, of several people


# ----------------------------------------------------------------------------- ids split over time

def test_ids_of_one_person_apart_in_time_are_joined():
    """Ids with the same mean feature that never (or in one view of 200) share a view become one; another
    person's id, and ids sharing many views, stay apart; a shared view's detections of the joined id become -1."""
    rng = np.random.default_rng(1)
    person = l2_normalize(rng.normal(size=(3, 16)))
    table = l2_normalize(np.repeat(person, 4, axis=0) + 0.05 * rng.normal(size=(12, 16)))  # rows 4p..4p+3: person p
    ids, rows = {}, {}
    for f in range(200):
        for cam in ("a", "b"):
            # person 0: id 0 before frame 100, id 2 after; person 1: id 1 throughout; person 2: id 3 in
            # frames 50-149 beside person 1's id 1 in every view
            ids[(cam, f)] = np.array([0 if f < 100 else 2, 1] + ([3] if 50 <= f < 150 else []))
            rows[(cam, f)] = np.array([f % 4, 4 + f % 4] + ([8 + f % 4] if 50 <= f < 150 else []))
    ids[("a", 120)] = np.array([2, 1, 3, 0])  # a chance cluster gave id 0 to a ghost in one view of id 2
    rows[("a", 120)] = np.array([0, 4, 8, 1])
    merged, joins = identities.merge_split_identities(ids, table, rows, 0.9)
    assert joins == 1
    assert [list(merged[("a", f)]) for f in (0, 120, 199)] == [[0, 1], [-1, 1, 3, -1], [0, 1]]
    assert list(merged[("b", 120)]) == [0, 1, 3]
    strict, joins = identities.merge_split_identities(ids, table, rows, 0.9, max_shared_views=0.0)
    assert joins == 0 and all(np.array_equal(strict[k], ids[k]) for k in ids)


def test_match_joins_the_split_ids_when_asked(scene_dir, scene):
    ids, report = match_people.match_scene(scene, match_people.merge_conf({"identity_merge_similarity": 0.9}),
                                           progress=False)
    assert report["identities_merged"] >= 0 and report["counts"]["identities"] == 3
    off_ids, off = match_people.match_scene(scene, match_people.merge_conf({}), progress=False)
    assert "identities_merged" not in off  # off by default
    assert _pooled_scores(scene_dir, ids)["f_score"] >= _pooled_scores(scene_dir, off_ids)["f_score"] - 1e-3


def test_released_features_give_the_same_ids(scene_dir, scene):
    """The pipeline's scene drops its re-ID features once they are pooled: the same ids, and the scene
    holds no feature afterwards (the stages after matching read none)."""
    own = load_scene(scene_dir)
    released, _ = match_people.match_scene(own, match_people.merge_conf({}), progress=False, release_features=True)
    kept, _ = match_people.match_scene(scene, match_people.merge_conf({}), progress=False)
    assert released.keys() == kept.keys() and all(np.array_equal(released[k], kept[k]) for k in kept)
    assert not own.has_features and scene.has_features
