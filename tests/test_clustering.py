"""Size- and source-constrained multi-step clustering (paper Sec. 3.2)."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import adjusted_rand_score

from pme_sfm.matching.clustering import (MultiStepClustering, kmeans_plusplus_seeds, reassign_violators,
                                         sample_distinguishability, shortest_path_repair,
                                         size_constrained_assignment, source_violations)


def people_frame(n_people=6, n_cams=5, dim=64, noise=0.15, seed=0, visible=1.0):
    """Unit features of n_people seen by n_cams cameras; returns X, cameras, person ids."""
    rng = np.random.default_rng(seed)
    proto = rng.normal(size=(n_people, dim))
    proto /= np.linalg.norm(proto, axis=1, keepdims=True)
    cams, ids = np.meshgrid(np.arange(n_cams), np.arange(n_people), indexing="ij")
    keep = rng.random(cams.shape) < visible
    cams, ids = cams[keep], ids[keep]
    X = proto[ids] + rng.normal(size=(len(ids), dim)) * noise
    return X / np.linalg.norm(X, axis=1, keepdims=True), cams, ids


def test_recovers_separable_people():
    X, cams, ids = people_frame(noise=0.05)
    est = MultiStepClustering(6).fit(X, groups=cams)
    assert adjusted_rand_score(ids, est.labels_) == 1.0
    assert est.cluster_centers_.shape == (6, 64)
    np.testing.assert_array_equal(est.fit_predict(X, groups=cams), est.labels_)


@pytest.mark.parametrize("seed", range(12))
def test_source_constraint_and_sizes_always_hold(seed):
    # Hard frames (heavy noise, occlusion) where step 1 does violate the source constraint.
    X, cams, _ = people_frame(noise=0.6, seed=seed, visible=0.8)
    n_cams = len(np.unique(cams))
    k = max(np.bincount(cams).max(), int(np.ceil(len(X) / n_cams)))
    est = MultiStepClustering(k, random_state=seed).fit(X, groups=cams)
    step1 = np.bincount(est.step1_labels_, minlength=k)
    assert step1.min() >= 2 and step1.max() <= n_cams
    labels = est.labels_
    assert (labels >= -1).all() and (labels < k).all()
    for c in range(k):
        members = cams[labels == c]
        assert len(members) == len(np.unique(members)), f"cluster {c} has two of one camera"
        assert len(members) <= n_cams
    # Only violators move; everyone else keeps its step-1 cluster.
    moved = np.flatnonzero(labels != est.step1_labels_)
    assert set(moved) <= set(est.violators_)


def test_violations_happen_in_step1_and_are_repaired():
    found = 0
    for seed in range(20):
        X, cams, ids = people_frame(noise=0.55, seed=seed)
        est = MultiStepClustering(6, random_state=seed).fit(X, groups=cams)
        found += len(est.violators_) > 0
    assert found > 0  # the source-constrained step is exercised by such frames


@pytest.mark.parametrize("min_size, max_size", [(2, 5), (3, 6), (5, 5), (0, 30), (1, 2)])
def test_assignment_is_exact(min_size, max_size):
    rng = np.random.default_rng(min_size * 10 + max_size)
    n, k = (30, 6) if max_size > 2 else (12, 6)
    cost = rng.random((n, k))
    a = size_constrained_assignment(cost, min_size, max_size, "assignment")
    b = size_constrained_assignment(cost, min_size, max_size, "linprog")
    for labels in (a, b):
        sizes = np.bincount(labels, minlength=k)
        assert sizes.min() >= min_size and sizes.max() <= max_size
    assert cost[np.arange(n), a].sum() == pytest.approx(cost[np.arange(n), b].sum())


@pytest.mark.parametrize("seed", range(4))
def test_nearest_cluster_shortcut_is_the_exact_optimum(seed):
    """Separated clusters: every sample's nearest cluster meets the bounds, and the shortcut that returns
    it without solving gives the optimum the LP finds."""
    rng = np.random.default_rng(seed)
    k = 3
    cost = rng.random((31 * k, k)) + 5.0
    truth = rng.permutation(np.repeat(np.arange(k), 31))
    cost[np.arange(len(truth)), truth] -= 5.0
    labels = size_constrained_assignment(cost, 2, 31, "assignment")
    lp = size_constrained_assignment(cost, 2, 31, "linprog")
    np.testing.assert_array_equal(labels, truth)
    np.testing.assert_array_equal(labels, lp)
    # bounds the nearest clusters break (50 nearest to one cluster of at most 40): solved, still exact
    crowd = rng.permutation(np.repeat(np.arange(k), [50, 30, 13]))
    cost = rng.random((len(crowd), k)) + 5.0
    cost[np.arange(len(crowd)), crowd] -= 5.0
    tight = size_constrained_assignment(cost, 2, 40, "assignment")
    assert np.bincount(tight, minlength=k).max() <= 40
    assert cost[np.arange(len(crowd)), tight].sum() == pytest.approx(
        cost[np.arange(len(crowd)), size_constrained_assignment(cost, 2, 40, "linprog")].sum())


def test_assignment_matches_brute_force():
    rng = np.random.default_rng(3)
    cost = rng.random((7, 3))
    best = min((cost[np.arange(7), list(lab)].sum(), lab)
               for lab in itertools.product(range(3), repeat=7)
               if np.bincount(lab, minlength=3).min() >= 2 and np.bincount(lab, minlength=3).max() <= 3)
    labels = size_constrained_assignment(cost, 2, 3)
    assert cost[np.arange(7), labels].sum() == pytest.approx(best[0])


def test_step2_keeps_the_member_nearest_the_centre():
    labels = np.array([0, 0, 0, 1, 1])
    groups = np.array([0, 0, 1, 0, 0])
    dist = np.array([[0.9, 1], [0.2, 1], [0.5, 1], [1, 0.3], [1, 0.1]])
    np.testing.assert_array_equal(source_violations(labels, groups, dist), [0, 3])


def test_sds_order_beats_input_order():
    # Clusters 0 and 1 hold cameras 0 and 1; samples 2 and 3 both come from camera 2 and
    # cannot share a cluster. Sample 2 is ambiguous (1.0 vs 1.1), sample 3 clearly
    # belongs to cluster 0 (1.0 vs 3.0). In input order sample 2 takes cluster 0 and pushes
    # sample 3 to its far cluster; in SDS order sample 3 goes first.
    dist = np.array([[0.1, 2.0], [2.0, 0.1], [1.0, 1.1], [1.0, 3.0]])
    groups = np.array([0, 1, 2, 2])
    kept = np.array([0, 1, -1, -1])
    assert sample_distinguishability(dist[3], np.array([True, True])) == pytest.approx(3.0)
    sds = reassign_violators(dist, kept, groups, np.array([2, 3]), max_size=3, order="sds")
    fifo = reassign_violators(dist, kept, groups, np.array([2, 3]), max_size=3, order="input")
    np.testing.assert_array_equal(sds, [0, 1, 1, 0])
    np.testing.assert_array_equal(fifo, [0, 1, 0, 1])
    total = lambda lab: dist[np.arange(4), lab].sum()
    assert total(sds) < total(fifo)


def test_sds_is_infinite_with_one_admissible_cluster_and_unplaceable_stays_unmatched():
    assert sample_distinguishability(np.array([1.0, 5.0]), np.array([False, True])) == np.inf
    dist = np.array([[0.1, 2.0], [2.0, 0.1], [1.0, 1.1]])
    groups = np.array([0, 0, 0])  # one camera: the third sample has nowhere to go
    labels = reassign_violators(dist, np.array([0, 1, -1]), groups, np.array([2]), max_size=3)
    np.testing.assert_array_equal(labels, [0, 1, -1])


def test_degenerate_inputs():
    X, cams, ids = people_frame(n_people=1, n_cams=4, noise=0.1)
    np.testing.assert_array_equal(MultiStepClustering(1).fit_predict(X, groups=cams), 0)
    # One camera: max_size = 1 -> each sample alone (min_size 1) or an error (min_size 2).
    X, cams, _ = people_frame(n_people=3, n_cams=1)
    np.testing.assert_array_equal(np.sort(MultiStepClustering(3, min_size=1).fit_predict(
        X, groups=cams)), [0, 1, 2])
    with pytest.raises(ValueError, match="min_size=2, max_size=1"):
        MultiStepClustering(3).fit(X, groups=cams)
    with pytest.raises(ValueError, match="only 3 samples"):
        MultiStepClustering(4, min_size=0).fit(X, groups=cams)
    with pytest.raises(ValueError, match="only 0 samples"):
        MultiStepClustering(1).fit(np.zeros((0, 8)), groups=np.zeros(0))
    with pytest.raises(ValueError, match="do not fit"):
        MultiStepClustering(1, max_size=2).fit(np.eye(3), groups=[0, 1, 2])
    with pytest.raises(ValueError, match="groups.shape"):
        MultiStepClustering(1).fit(np.eye(3), groups=[0, 1])


def test_more_people_than_a_camera_sees_leaves_extra_unmatched():
    # K smaller than one camera's count: the source constraint cannot place everyone.
    X, cams, _ = people_frame(n_people=3, n_cams=2, noise=0.05)
    labels = MultiStepClustering(2, min_size=2, max_size=3).fit_predict(X, groups=cams)
    assert (labels == -1).sum() == 2
    for c in (0, 1):
        assert len(np.unique(cams[labels == c])) == (labels == c).sum()


def test_deterministic_and_honours_random_state():
    X, cams, _ = people_frame(noise=0.5, seed=4)
    a = MultiStepClustering(6, random_state=7).fit(X, groups=cams)
    b = MultiStepClustering(6, random_state=7).fit(X, groups=cams)
    np.testing.assert_array_equal(a.labels_, b.labels_)
    assert MultiStepClustering(6).get_params()["max_size"] is None  # __init__ only stores


def test_pair_cost_can_override_ambiguous_appearance():
    # Two people with identical appearance in two cameras: only the pair cost tells them apart.
    X = np.array([[1.0, 0], [1.0, 0], [1.0, 0], [1.0, 0]])
    groups = np.array([0, 0, 1, 1])
    pair = np.full((4, 4), np.nan)
    pair[0, 3] = pair[3, 0] = pair[1, 2] = pair[2, 1] = 0.0
    pair[0, 2] = pair[2, 0] = pair[1, 3] = pair[3, 1] = 5.0
    for seed in range(5):
        labels = MultiStepClustering(2, pair_weight=1.0, random_state=seed).fit_predict(
            X, groups=groups, pair_cost=pair)
        assert labels[0] == labels[3] and labels[1] == labels[2] and labels[0] != labels[1]


# ----------------------------------------------------------------------------- the fast step 1 against a plain one

def reference_assignment(cost, min_size, max_size):
    """The size-constrained assignment as an assignment problem every time (no shortcut)."""
    from scipy.optimize import linear_sum_assignment

    n, k = cost.shape
    slots = min(max_size, n - (k - 1) * min_size)
    slot_cost = np.repeat(cost, slots, axis=1)
    slot_cost[:, (np.arange(k * slots) % slots) < min_size] -= n * float(np.ptp(cost)) + 1.0
    return linear_sum_assignment(slot_cost)[1] // slots


def reference_step1(X, groups, pair_cost, k, min_size, max_size, n_init=4, max_iter=30, pair_weight=1.0, seed=0):
    """Step 1 as the clustering did it before kmeans_step.py: restarts one after the other, each iterated
    until its assignment is stable or max_iter. Returns (objective, labels, iterations) of the best."""
    from pme_sfm.matching.clustering import cluster_means, half_sq_distances, pair_cost_to_clusters

    rng = np.random.default_rng(seed)
    pair = None
    if pair_cost is not None:
        usable = np.isfinite(pair_cost) & (groups[:, None] != groups[None, :])
        pair = (np.where(usable, pair_cost, 0.0), usable, float(np.nanmedian(pair_cost)))

    def costs(centers, labels):
        cost = half_sq_distances(X, centers)
        if pair is not None and labels is not None:
            cost = cost + pair_weight * pair_cost_to_clusters(pair[0], labels, groups, k, pair[2], pair[1])
        return cost

    best = None
    for _ in range(n_init):
        centers, labels = X[kmeans_plusplus_seeds(X, k, rng)], None
        for it in range(1, max_iter + 1):
            new = reference_assignment(costs(centers, labels), min_size, max_size)
            centers = cluster_means(X, new, centers)
            stable, labels = labels is not None and np.array_equal(new, labels), new
            if stable:
                break
        objective = costs(centers, labels)[np.arange(len(X)), labels].sum()
        if best is None or objective < best[0] - 1e-12:
            best = (objective, labels, it)
    return best


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_people=st.integers(2, 7), n_cams=st.integers(2, 9),
       noise=st.floats(0.05, 0.8), with_pair=st.booleans(), min_size=st.integers(0, 2))
def test_fast_step1_gives_the_plain_labels(seed, n_people, n_cams, noise, with_pair, min_size):
    """kmeans_step.constrained_kmeans (restarts in lock-step, shortest-path repairs, followers, cycles
    jumped) ends where the restarts one after the other with the assignment problem end."""
    X, cams, ids = people_frame(n_people, n_cams, dim=16, noise=noise, seed=seed, visible=0.85)
    if np.bincount(cams).max() > n_people or len(X) < 2 * n_people:
        return
    pair = None
    if with_pair:
        rng = np.random.default_rng(seed + 1)
        pair = np.where(ids[:, None] == ids[None, :], 0.2, 1.5) + rng.random((len(X), len(X)))
        pair = np.where(rng.random(pair.shape) < 0.2, np.nan, (pair + pair.T) / 2)
    est = MultiStepClustering(n_people, min_size=min_size, random_state=seed % 1000, pair_weight=0.5)
    est.fit(X, groups=cams, pair_cost=pair)
    objective, labels, iterations = reference_step1(X, cams, pair, n_people, min_size, len(np.unique(cams)),
                                                    pair_weight=0.5, seed=seed % 1000)
    np.testing.assert_array_equal(est.step1_labels_, labels)
    assert est.inertia_ == pytest.approx(objective, rel=1e-9, abs=1e-9) and est.n_iter_ == iterations


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 8), n=st.integers(1, 60), crowd=st.floats(0, 1))
def test_shortest_path_repair_is_the_exact_assignment(seed, k, n, crowd):
    rng = np.random.default_rng(seed)
    n = max(n, k)
    min_size = int(rng.integers(0, n // k + 1))
    max_size = int(rng.integers(max(min_size, 1, -(-n // k)), n + 1))
    cost = rng.random((n, k))
    cost[:, 0] -= crowd  # many samples nearest to one cluster
    nearest = cost.argmin(1)
    labels = shortest_path_repair(cost, nearest, min_size, max_size)
    sizes = np.bincount(labels, minlength=k)
    assert sizes.min() >= min_size and sizes.max() <= max_size
    np.testing.assert_array_equal(labels, reference_assignment(cost, min_size, max_size))
