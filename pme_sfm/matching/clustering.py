"""Size- and source-constrained multi-step clustering (paper Sec. 3.2).

Step 1, size-constrained pre-clustering: k-means whose assignment step gives every
cluster between ``min_size`` and ``max_size`` members. As in Bradley, Bennett & Demiriz
(2000, "Constrained k-means clustering") the assignment step is a min-cost-flow
(transportation) problem, solved exactly every iteration:
- ``solver="assignment"`` (default): the transportation problem with unit supplies written
  as an assignment problem (cluster k becomes ``max_size`` slots, its first ``min_size``
  slots carry a large bonus so they are all filled), solved by
  ``scipy.optimize.linear_sum_assignment``. Exact and ~50x faster than an LP for a frame.
- ``solver="linprog"``: the transportation LP solved by HiGHS (``scipy.optimize.linprog``);
  its constraint matrix is totally unimodular, so the vertex solution is integral.
k-means++ seeding, ``n_init`` restarts, the lowest objective (sum of 1/2 squared
distances) is kept. Step 1 lives in kmeans_step.py (the restarts in lock-step; a few samples out of
bounds moved by shortest paths before any assignment problem).

Step 2, false-match detection: members of one cluster that come from the same camera
(``groups``) violate the source constraint.

Step 3, source-constrained post-clustering: in each violating (cluster, camera) group the
member nearest the cluster centre is kept ("correct"); the others are removed, the centres
are recomputed from the kept members and the removed samples are re-assigned one at a
time, the one with the highest Sample Distinguishability Score first (SDS = second-smallest
over smallest distance to the admissible centres; +inf when only one cluster is admissible),
each to its nearest admissible centre. Admissible = no member from the sample's camera and
fewer than ``max_size`` members. A sample with no admissible cluster stays unmatched (-1).

The output never violates the source constraint or ``max_size``; ``min_size`` holds for
step 1 (``step1_labels_``) but step 3 can leave a cluster smaller (e.g. two people of one
camera that step 1 put alone together).
"""
from __future__ import annotations

import logging

import numpy as np
from sklearn.base import BaseEstimator, ClusterMixin

from pme_sfm.matching.kmeans_step import (SOLVERS, cluster_means, constrained_kmeans,  # noqa: F401
                                          half_sq_distances, kmeans_plusplus_seeds, pair_cost_to_clusters,
                                          shortest_path_repair, size_constrained_assignment)

logger = logging.getLogger(__name__)

REASSIGN_ORDERS = ("sds", "input")


# ----------------------------------------------------------------------------- steps 2, 3 (step 1: kmeans_step.py)

def source_violations(labels: np.ndarray, groups: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Step 2: indices of samples sharing a cluster with a sample of the same group.

    In each violating (cluster, group) the member with the smallest ``dist[i, label_i]`` is
    the correct one and is not returned; the others are, in input order.
    """
    order = np.lexsort((dist[np.arange(len(labels)), np.maximum(labels, 0)], groups, labels))
    lab, grp = labels[order], groups[order]
    repeat = np.zeros(len(order), dtype=bool)
    repeat[1:] = (lab[1:] == lab[:-1]) & (grp[1:] == grp[:-1]) & (lab[1:] >= 0)
    return np.sort(order[repeat])


def sample_distinguishability(dist_row: np.ndarray, admissible: np.ndarray) -> float:
    """SDS of one sample: 2nd-smallest / smallest distance to admissible centres.

    +inf with one admissible cluster (or a zero smallest distance); -inf with none.
    """
    d = np.sort(dist_row[admissible])
    if len(d) == 0:
        return -np.inf
    if len(d) == 1 or d[0] <= 0:
        return np.inf
    return float(d[1] / d[0])


def reassign_violators(dist: np.ndarray, labels: np.ndarray, groups: np.ndarray,
                       violators: np.ndarray, max_size: int, order: str = "sds") -> np.ndarray:
    """Step 3: assign ``violators`` (label -1 in ``labels``) one by one; returns new labels.

    dist: [N x K] distances to the centres of the kept members.
    order: "sds" (highest SDS first, the paper's) or "input" (as given; for ablation).
    """
    if order not in REASSIGN_ORDERS:
        raise ValueError(f"{order=} but expected one of {REASSIGN_ORDERS}.")
    labels = labels.copy()
    k = dist.shape[1]
    n_groups = int(groups.max()) + 1 if len(groups) else 0
    # has_group[k, g]: cluster k already holds a sample of group g.
    has_group = np.zeros((k, n_groups), dtype=bool)
    valid = labels >= 0
    has_group[labels[valid], groups[valid]] = True
    size = np.bincount(labels[valid], minlength=k)
    pending = list(violators)
    while pending:
        adm = [~has_group[:, groups[i]] & (size < max_size) for i in pending]
        if order == "sds":
            scores = [sample_distinguishability(dist[i], a) for i, a in zip(pending, adm)]
            pick = int(np.argmax(scores))  # ties: the first in input order
        else:
            pick = 0
        i, a = pending.pop(pick), adm[pick]
        if not a.any():
            continue  # no cluster can take it: stays unmatched
        c = int(np.flatnonzero(a)[np.argmin(dist[i, a])])
        labels[i] = c
        has_group[c, groups[i]] = True
        size[c] += 1
    return labels


# ----------------------------------------------------------------------------- estimator

class MultiStepClustering(ClusterMixin, BaseEstimator):
    """PME's size- and source-constrained clustering of one frame's detections.

    n_clusters: K, the number of people.
    min_size: fewest members per cluster in step 1 (paper: 2, a person needs two views).
    max_size: most members per cluster; None = the number of distinct groups (cameras).
    n_init: k-means restarts; the lowest step-1 objective is kept.
    max_iter: k-means iterations per restart (stops earlier when the assignment is stable).
    solver: "assignment" or "linprog" (see the module docstring); both exact.
    reassign_order: "sds" (the paper's) or "input" (ablation).
    pair_weight: weight of ``fit``'s optional pairwise cost in the assignment costs.
    random_state: seed of the k-means++ seeding.

    Attributes after ``fit``: labels_ [N] (-1 = no admissible cluster), cluster_centers_ [K x D]
    (means of the final members), step1_labels_ [N], violators_ (indices re-assigned in step 3),
    inertia_ (step-1 objective), n_iter_ (k-means iterations of the kept restart).
    """

    def __init__(self, n_clusters: int, min_size: int = 2, max_size: int | None = None,
                 n_init: int = 4, max_iter: int = 30, solver: str = "assignment",
                 reassign_order: str = "sds", pair_weight: float = 1.0, random_state=0):
        self.n_clusters = n_clusters
        self.min_size = min_size
        self.max_size = max_size
        self.n_init = n_init
        self.max_iter = max_iter
        self.solver = solver
        self.reassign_order = reassign_order
        self.pair_weight = pair_weight
        self.random_state = random_state

    def _validate(self, X, groups, pair_cost):
        X = np.asarray(X, dtype=float)
        if X.ndim != 2:
            raise ValueError(f"{X.shape=} but expected (N, D).")
        if not np.isfinite(X).all():
            raise ValueError("X contains NaN or infinity.")
        n = len(X)
        if groups is None:
            groups = np.arange(n)
        groups = np.asarray(groups)
        if groups.shape != (n,):
            raise ValueError(f"{groups.shape=} but expected ({n},), one group (camera) per sample.")
        distinct, groups = np.unique(groups, return_inverse=True)
        if pair_cost is not None:
            pair_cost = np.asarray(pair_cost, dtype=float)
            if pair_cost.shape != (n, n):
                raise ValueError(f"{pair_cost.shape=} but expected ({n}, {n}).")
        k = int(self.n_clusters)
        if k < 1:
            raise ValueError(f"n_clusters={self.n_clusters} but expected >= 1.")
        if k > n:
            raise ValueError(f"n_clusters={k} but only {n} samples.")
        max_size = len(distinct) if self.max_size is None else int(self.max_size)
        min_size = int(self.min_size)
        if min_size < 0 or max_size < max(min_size, 1):
            raise ValueError(f"min_size={min_size}, max_size={max_size}: expected "
                             "0 <= min_size <= max_size, max_size >= 1.")
        if n < k * min_size:
            raise ValueError(f"{n} samples cannot fill {k} clusters of at least {min_size}; "
                             "lower n_clusters or min_size.")
        if n > k * max_size:
            raise ValueError(f"{n} samples do not fit into {k} clusters of at most {max_size}; "
                             "raise n_clusters or max_size.")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver={self.solver!r} but expected one of {SOLVERS}.")
        if self.reassign_order not in REASSIGN_ORDERS:
            raise ValueError(f"reassign_order={self.reassign_order!r} but expected one of "
                             f"{REASSIGN_ORDERS}.")
        return X, groups, pair_cost, k, min_size, max_size

    def fit(self, X, y=None, groups=None, pair_cost=None):
        """Cluster X [N x D]; groups [N] = camera of each sample (None = all distinct).

        pair_cost: optional [N x N] extra cost between samples (e.g. an epipolar distance,
        NaN = unknown), added, times ``pair_weight``, as each sample's mean cost to a
        cluster's members from other cameras.
        """
        X, groups, pair_cost, k, min_size, max_size = self._validate(X, groups, pair_cost)
        rng = np.random.default_rng(self.random_state)
        pair = None
        if pair_cost is not None:  # what every restart and iteration needs, once
            usable = np.isfinite(pair_cost) & (groups[:, None] != groups[None, :])
            known = pair_cost[~np.isnan(pair_cost)]  # np.nanmedian's value, without its copies and checks
            neutral = float(np.median(known)) if np.isfinite(pair_cost).any() else 0.0
            pair = (np.where(usable, pair_cost, 0.0), usable, neutral)
        sq = (X * X).sum(1)
        # squared distances for the k-means++ seedings of all restarts (one product, not N per restart)
        gram = X @ X.T if len(X) <= 4000 else None
        sq_dist = np.maximum(sq[:, None] - 2.0 * gram + sq[None], 0.0) if gram is not None else None
        # the seedings draw from rng in restart order, as restarts run one after the other would
        seeds = np.array([kmeans_plusplus_seeds(X, k, rng, sq_dist) for _ in range(max(int(self.n_init), 1))])
        best = None
        for run in constrained_kmeans(X, seeds, min_size, max_size, pair, self.pair_weight, int(self.max_iter),
                                      self.solver, gram if len(X) <= 2 * X.shape[1] else None):
            if best is None or run[2] < best[2] - 1e-12:
                best = run
        labels, centers, self.inertia_, self.n_iter_, cost = best
        self.step1_labels_ = labels.copy()

        # Distances for steps 2-3: Euclidean without a pair cost (cost = d^2 / 2).
        dist = np.sqrt(2.0 * np.maximum(cost, 0.0))
        violators = source_violations(labels, groups, dist)
        self.violators_ = violators
        if len(violators):
            kept = labels.copy()
            kept[violators] = -1
            centers = cluster_means(X, kept, centers)
            cost = half_sq_distances(X, centers)
            if pair is not None:
                cost = cost + self.pair_weight * pair_cost_to_clusters(pair[0], kept, groups, k, pair[2], pair[1])
            dist = np.sqrt(2.0 * np.maximum(cost, 0.0))
            labels = reassign_violators(dist, kept, groups, violators, max_size,
                                        self.reassign_order)
            centers = cluster_means(X, labels, centers)
        self.labels_ = labels
        self.cluster_centers_ = centers
        return self

    def fit_predict(self, X, y=None, groups=None, pair_cost=None):
        return self.fit(X, groups=groups, pair_cost=pair_cost).labels_
