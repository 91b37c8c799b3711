"""Step 1 of the multi-step clustering (clustering.py): size-constrained k-means, all restarts at once.

The assignment step gives every cluster between ``min_size`` and ``max_size`` members, solved exactly
(Bradley, Bennett & Demiriz 2000): each sample's nearest cluster when that meets the bounds (then it is the
optimum); a few samples out of bounds are moved by successive shortest paths over the clusters
(``shortest_path_repair``); otherwise the transportation problem is solved as an assignment problem
(``solver="assignment"``, scipy's ``linear_sum_assignment``) or an LP (``solver="linprog"``, HiGHS).

The ``n_init`` restarts run in lock-step (``constrained_kmeans``): one matrix product per iteration for the
distances of all restarts, computed from the samples' Gram matrix and each cluster's member weights, so a
frame costs a few dozen numpy calls per iteration whatever the restarts. Each restart stops when its
assignment is stable, as it would on its own.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

SOLVERS = ("assignment", "linprog")
_FAR = 1e300  # marks the samples a cluster does not hold in shortest_path_repair
MAX_PATH_MOVES = 8  # up to this many samples out of bounds, and this many clusters: shortest_path_repair
MAX_PATH_CLUSTERS = 12  # instead of the assignment problem (each move is a shortest path over the clusters)


def half_sq_distances(X: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """1/2 ||x_i - c_k||^2, [N x K] (the paper's objective term)."""
    d2 = (X * X).sum(1)[:, None] - 2.0 * X @ centers.T + (centers * centers).sum(1)[None, :]
    return 0.5 * np.maximum(d2, 0.0)


def size_constrained_assignment(cost: np.ndarray, min_size: int, max_size: int,
                                solver: str = "assignment") -> np.ndarray:
    """Exact min-cost assignment of N samples to K clusters with min_size <= |cluster| <= max_size.

    cost: [N x K] finite. Returns labels [N]. Raises ValueError when the bounds are infeasible.
    """
    n, k = cost.shape
    if n < k * min_size or n > k * max_size:
        raise ValueError(f"cannot put {n} samples into {k} clusters of {min_size}..{max_size} "
                         "members each.")
    if solver == "assignment":
        # The nearest cluster of every sample is optimal without the bounds; when it meets them it is the
        # optimum with them too (exact, and most frames of well-separated people need nothing more).
        nearest = cost.argmin(1)
        sizes = np.bincount(nearest, minlength=k)
        if sizes.min() >= min_size and sizes.max() <= max_size:
            return nearest
        moves = int(np.maximum(sizes - max_size, 0).sum() + np.maximum(min_size - sizes, 0).sum())
        if moves <= MAX_PATH_MOVES and k <= MAX_PATH_CLUSTERS:  # a few out of bounds: cheaper than the solver
            return shortest_path_repair(cost, nearest, min_size, max_size)
        # At most n - (k - 1) * min_size members fit in one cluster anyway.
        slots = min(max_size, n - (k - 1) * min_size)
        span = float(cost.max() - cost.min()) if cost.size else 0.0
        # Bonus so large that any solution leaving a mandatory slot empty costs more.
        bonus = n * span + 1.0
        slot_cost = np.repeat(cost, slots, axis=1)  # column k * slots + s
        mandatory = (np.arange(k * slots) % slots) < min_size
        slot_cost[:, mandatory] -= bonus
        _, cols = linear_sum_assignment(slot_cost)
        return cols // slots
    if solver == "linprog":
        from scipy.optimize import linprog
        from scipy.sparse import coo_matrix, vstack

        idx = np.arange(n * k).reshape(n, k)  # variable A[i, k]
        rows_eq = np.repeat(np.arange(n), k)
        a_eq = coo_matrix((np.ones(n * k), (rows_eq, idx.ravel())), shape=(n, n * k))
        col_sum = coo_matrix((np.ones(n * k), (np.tile(np.arange(k), n), idx.ravel())),
                             shape=(k, n * k))
        a_ub = vstack([col_sum, -col_sum]).tocsr()
        b_ub = np.concatenate([np.full(k, max_size), np.full(k, -min_size)])
        res = linprog(cost.ravel(), A_ub=a_ub, b_ub=b_ub, A_eq=a_eq.tocsr(), b_eq=np.ones(n),
                      bounds=(0, 1), method="highs")
        if res.status != 0:
            raise ValueError(f"size-constrained assignment LP failed: {res.message}")
        return res.x.reshape(n, k).argmax(1)
    raise ValueError(f"{solver=} but expected one of {SOLVERS}.")


def shortest_path_repair(cost: np.ndarray, labels: np.ndarray, min_size: int, max_size: int) -> np.ndarray:
    """The exact size-constrained assignment from the nearest clusters ``labels``, by successive shortest
    paths on the clusters (plus a sink node t) rather than the N x N assignment problem.

    The min-cost flow behind it: sample -> cluster (cost), cluster -> t (min_size slots that must be
    filled, max_size - min_size free ones). The nearest clusters are that flow's optimum without the
    bounds; each step moves one unit from an excess node (a cluster above max_size, else t while a
    cluster is below min_size) along a cheapest path to a deficit node (a cluster below min_size, or t
    while a cluster is above max_size). Arc p -> q moves p's member that is cheapest to move to q;
    p -> t and t -> q let p grow (below max_size) and q shrink (above min_size). Augmenting on shortest
    paths keeps the flow optimal, so the result is the optimum (the assignment solver's on ties aside).
    Bounds must be feasible.
    """
    n, k = cost.shape
    labels, rows, t = labels.copy(), np.arange(n), k
    tail, head = np.indices((k, k))
    while True:
        sizes = np.bincount(labels, minlength=k).tolist()
        over = [p for p in range(k) if sizes[p] > max_size]
        under = [q for q in range(k) if sizes[q] < min_size]
        if not over and not under:
            return labels
        # move[i, p, q]: cost of moving member i of p to q (+_FAR for samples not in p)
        delta = cost - cost[rows, labels][:, None]
        move = delta[:, None, :] + _FAR * (labels[:, None] != np.arange(k))[:, :, None]
        who = move.argmin(0)
        cheapest = move[who, tail, head].tolist()
        arc = [[cheapest[p][q] if p != q and cheapest[p][q] < _FAR / 2 else None for q in range(k)]
               + [0.0 if sizes[p] < max_size else None] for p in range(k)]
        arc.append([0.0 if sizes[q] > min_size else None for q in range(k)] + [None])
        start = over[0] if over else t
        dist, pred = _bellman_ford(arc, start)
        excess_t = sum(min_size - sizes[q] for q in under) - sum(sizes[p] - max_size for p in over)
        targets = under + ([t] if excess_t < 0 else [])
        node = min((q for q in targets if dist[q] is not None), key=lambda q: dist[q], default=None)
        if node is None:
            raise ValueError("size bounds infeasible for the repair")
        while node != start:
            prev = pred[node]
            if prev != t and node != t:
                labels[who[prev, node]] = node
            node = prev


def _bellman_ford(arc: list, start: int) -> tuple[list, list]:
    """Shortest distances and predecessors from ``start`` over a dense arc-cost table (None = no arc;
    no negative cycles). Plain Python: a handful of nodes, where numpy's per-call cost dominates."""
    m = len(arc)
    dist, pred = [None] * m, [-1] * m
    dist[start] = 0.0
    for _ in range(m):
        changed = False
        for u in range(m):
            du = dist[u]
            if du is None:
                continue
            for v, c in enumerate(arc[u]):
                if c is not None and (dist[v] is None or du + c < dist[v]):
                    dist[v], pred[v], changed = du + c, u, True
        if not changed:
            break
    return dist, pred


def kmeans_plusplus_seeds(X: np.ndarray, n_clusters: int, rng: np.random.Generator,
                          sq_dist: np.ndarray | None = None) -> np.ndarray:
    """k-means++ seeding (Arthur & Vassilvitskii 2007): indices [K] of the initial centres.

    sq_dist: [N x N] squared distances between the samples, when computed once for several seedings."""
    n = len(X)

    def from_sample(i):
        return sq_dist[i] if sq_dist is not None else ((X - X[i]) ** 2).sum(1)

    seeds = [int(rng.integers(n))]
    d2 = from_sample(seeds[0])
    for _ in range(1, n_clusters):
        total = d2.sum()
        if total > 0:  # rng.choice(n, p=d2 / total), written out (the same draw, without its checks)
            cdf = np.cumsum(d2 / total)
            nxt = min(int(np.searchsorted(cdf / cdf[-1], rng.random(), side="right")), n - 1)
        else:
            nxt = int(rng.integers(n))
        seeds.append(nxt)
        d2 = np.minimum(d2, from_sample(nxt))
    return np.array(seeds)


def cluster_means(X: np.ndarray, labels: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Mean of each cluster's members [K x D]; clusters without members keep ``fallback``."""
    k = len(fallback)
    valid = labels >= 0
    member = np.zeros((k, len(X)))
    member[labels[valid], np.flatnonzero(valid)] = 1.0  # one matrix product instead of np.add.at (20x slower)
    sums = member @ X
    counts = np.bincount(labels[valid], minlength=k)
    out = fallback.copy()
    has = counts > 0
    out[has] = sums[has] / counts[has, None]
    return out


def pair_cost_to_clusters(pair_cost: np.ndarray, labels: np.ndarray, groups: np.ndarray,
                          n_clusters: int, neutral: float, usable: np.ndarray | None = None) -> np.ndarray:
    """Mean pairwise cost [N x K] of each sample to the other-camera members of each cluster.

    pair_cost [N x N] (NaN = unknown); a cluster with no usable member gets ``neutral``. usable: the
    [N x N] mask of known costs between different cameras, when computed once for many calls (then
    ``pair_cost`` may hold anything where it is False)."""
    n = len(labels)
    onehot = np.zeros((n, n_clusters))
    valid = labels >= 0
    onehot[np.flatnonzero(valid), labels[valid]] = 1.0
    if usable is None:
        usable = np.isfinite(pair_cost) & (groups[:, None] != groups[None, :])
        pair_cost = np.where(usable, pair_cost, 0.0)
    total = pair_cost @ onehot
    count = usable.astype(float) @ onehot
    return np.where(count > 0, total / np.maximum(count, 1), neutral)


def constrained_kmeans(X: np.ndarray, seeds: np.ndarray, min_size: int, max_size: int, pair: tuple | None,
                       pair_weight: float, max_iter: int, solver: str = "assignment",
                       gram: np.ndarray | None = None) -> list[tuple]:
    """Size-constrained k-means from every seeding [R x K] (indices into X) at once.

    pair: None or (pair cost with 0 where unusable, usable mask, neutral cost): ``pair_weight`` times each
    sample's mean pair cost to the previous assignment's clusters is added from the second iteration on.
    gram: X @ X.T when it is cheaper than the products through X (N not much above D).
    Returns per restart (labels [N], centres [K x D], objective, iterations, costs [N x K]), each what
    that restart alone would give: a restart stops when its assignment is stable, or after ``max_iter``
    iterations."""
    n, (r, k) = len(X), seeds.shape
    sq = (X * X).sum(1)
    weights = np.zeros((n, r * k))  # column r*K + j: the weights of restart r's centre j over the samples
    weights[seeds.ravel(), np.arange(r * k)] = 1.0
    stacked = None if pair is None else np.concatenate([pair[0], pair[1].astype(float)])
    costs = lambda w, onehot: _restart_costs(X, gram, sq, w, stacked, onehot, pair, pair_weight)
    labels, n_iter, leader = _iterate(costs, weights, n, k, min_size, max_size, solver, max_iter)
    centers = (weights.T @ X).reshape(r, k, -1)
    rows, out = np.arange(n), {}
    for i in leader:  # a follower gets its leader's figures
        if i not in out:
            out[i] = _final(X, labels[:, i], centers[i], int(n_iter[i]), pair, pair_weight, rows)
    return [out[i] for i in leader]


def _final(X, labels, fallback, n_iter, pair, pair_weight, rows) -> tuple:
    """A restart's result computed as the restarts one after the other compute it (the centres from the
    members, costs from the centres): the same numbers, so ties decide alike in steps 2 and 3 (two samples
    of one camera alone in a cluster are exactly as far from its centre)."""
    centers = cluster_means(X, labels, fallback)  # an empty cluster keeps its centre
    cost = half_sq_distances(X, centers)
    if pair is not None:
        cost = cost + pair_weight * pair_cost_to_clusters(pair[0], labels, None, len(centers), pair[2], pair[1])
    return labels.copy(), centers, float(cost[rows, labels].sum()), n_iter, cost


def _iterate(costs, weights, n, k, min_size, max_size, solver, max_iter) -> tuple:
    """The lock-step iterations (``weights`` updated in place). Two shortcuts, both exact: a restart whose
    partition equals an earlier restart's follows it (``_follow``); a restart back at an assignment it
    had before (all clusters filled both times, so the same centres) repeats that cycle to ``max_iter``
    (the pair term can make k-means alternate between two assignments), so its last assignment is known
    without iterating. Returns labels [N x R], iterations [R], leader [R]."""
    r = weights.shape[1] // k
    labels, onehot, history = np.zeros((n, r), dtype=int), None, []
    active, n_iter, leader = np.ones(r, dtype=bool), np.zeros(r, dtype=int), np.arange(r)
    for it in range(1, max_iter + 1):
        new = _assign(costs(weights, onehot).reshape(n, r, k), min_size, max_size, solver, active)
        onehot = (new[:, :, None] == np.arange(k)).reshape(n, r * k).astype(float)
        counts = onehot.sum(0)
        has = counts > 0  # an empty cluster keeps its centre
        stable = (new == labels).all(0) & (it > 1)
        update = np.repeat(active, k) & has
        weights[:, update] = onehot[:, update] / counts[update]
        labels[:, active] = new[:, active]
        n_iter[active] = it
        active &= ~stable
        full = has.reshape(r, k).all(1)
        history.append((labels.copy(), full))
        for i in np.flatnonzero(active & full):
            before = [t for t in range(it - 2)
                      if history[t][1][i] and np.array_equal(history[t][0][:, i], labels[:, i])]
            if before:  # iterations before[0] + 1 and it hold the same state: a cycle of it - 1 - before[0]
                start, period = before[0] + 1, it - 1 - before[0]
                last = history[start - 1 + (max_iter - start) % period][0][:, i]
                labels[:, i], n_iter[i], active[i] = last, max_iter, False
                member = last[:, None] == np.arange(k)
                weights[:, i * k:(i + 1) * k] = member / member.sum(0)
        _follow(labels, active, leader, k)
        if not active.any():
            break
    return labels, n_iter, leader


def _follow(labels: np.ndarray, active: np.ndarray, leader: np.ndarray, k: int) -> None:
    """Active restarts whose partition (labels up to a renumbering, no cluster empty, so the centres are
    its means) equals an earlier active restart's stop here and take its result at the end: from the
    same partition both take the same steps (in place)."""
    idx = np.flatnonzero(active)
    if len(idx) < 2:
        return
    lab = labels[:, idx].T
    member = lab[:, :, None] == np.arange(k)  # [R' x N x K]
    full = member.any(1).all(1)
    # renumber each restart's clusters by their first member: equal partitions give equal labels
    rank = member.argmax(1).argsort(1).argsort(1)
    canon = rank[np.arange(len(idx))[:, None], lab]
    for b in range(1, len(idx)):
        for a in range(b):
            if full[a] and full[b] and active[idx[a]] and np.array_equal(canon[a], canon[b]):
                active[idx[b]], leader[idx[b]] = False, idx[a]
                break

def _restart_costs(X, gram, sq, weights, stacked, onehot, pair, pair_weight) -> np.ndarray:
    """[N x R*K] 1/2 squared distances to the centres given by ``weights``, plus the pair term of the
    assignment ``onehot`` (None before the first assignment)."""
    cross = gram @ weights if gram is not None else X @ (X.T @ weights)  # x_i . c
    d2 = sq[:, None] - 2.0 * cross + (weights * cross).sum(0)  # ||c||^2 = w . G w
    cost = 0.5 * np.maximum(d2, 0.0)
    if stacked is not None and onehot is not None:
        n = len(sq)
        sums = stacked @ onehot
        cost += pair_weight * np.where(sums[n:] > 0, sums[:n] / np.maximum(sums[n:], 1), pair[2])
    return cost


def _assign(cost: np.ndarray, min_size: int, max_size: int, solver: str, active: np.ndarray) -> np.ndarray:
    """size_constrained_assignment of every active restart's costs [N x R x K] -> labels [N x R]: the
    nearest clusters of all restarts at once, the solver only where they break a bound."""
    if solver != "assignment":
        return np.stack([size_constrained_assignment(np.ascontiguousarray(cost[:, i]), min_size, max_size, solver)
                         for i in range(cost.shape[1])], 1)
    nearest = cost.argmin(2)
    sizes = (nearest[:, :, None] == np.arange(cost.shape[2])).sum(0)
    broken = active & ((sizes.min(1) < min_size) | (sizes.max(1) > max_size))
    for i in np.flatnonzero(broken):
        nearest[:, i] = size_constrained_assignment(np.ascontiguousarray(cost[:, i]), min_size, max_size, solver)
    return nearest
