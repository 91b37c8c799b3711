"""Steps 2-3 of the geometric matching (``geometric.match_by_geometry``): per-frame cross-view costs from the
pair geometries, smoothed along the tracklets, detections grouped across cameras per frame, and the groups
linked into people over time.

Vectorised: the smoothing is one windowed median per camera pair over all its (tracklet pair, frame)
entries, and the agglomeration keeps the group-to-group sums, counts and maxima of the costs as matrices
(merging two groups adds or maxes two rows), so a frame of N detections costs O(N^3) array work and no
Python loop over pairs. Pure: no I/O. Deterministic.
"""
from __future__ import annotations

import itertools

import numpy as np
from scipy.optimize import linear_sum_assignment

from pme_sfm.geometry import symmetric_epipolar_px
from pme_sfm.matching.tracklet_ransac import focal_px


def cost_normalised(xa, sa, xb, sb, E, fa, fb, min_common_joints: int = 1) -> np.ndarray:
    """[Pa x Pb] mean symmetric epipolar distance (px) over shared joints; inf without enough.

    xa [Pa x J x 2], xb [Pb x J x 2] normalised joints; sa [Pa x J], sb [Pb x J] usable joints."""
    out = np.full((len(xa), len(xb)), np.inf)
    if not len(xa) or not len(xb):
        return out
    d = symmetric_epipolar_px(E, xa[:, None], xb[None], fa, fb)  # [Pa x Pb x J]
    both = sa[:, None] & sb[None]
    n = both.sum(-1)
    mean = np.where(both, d, 0.0).sum(-1) / np.maximum(n, 1)
    ok = n >= max(min_common_joints, 1)
    out[ok] = mean[ok]
    return out


def frame_costs(cameras, poses, geometries, norm, conf) -> dict:
    """Raw per-frame costs {(cam_a, cam_b, frame): [Pa x Pb]} for the pairs with a geometry."""
    raw = {}
    for (cam_a, cam_b), geom in geometries.items():
        fa, fb = focal_px(cameras[cam_a]), focal_px(cameras[cam_b])
        for f in sorted(set(poses[cam_a]) & set(poses[cam_b])):
            (xa, sa), (xb, sb) = norm[(cam_a, f)], norm[(cam_b, f)]
            raw[(cam_a, cam_b, f)] = cost_normalised(xa, sa, xb, sb, geom.E, fa, fb, conf["min_common_joints"])
    return raw


def windowed_median(key: np.ndarray, frame: np.ndarray, value: np.ndarray, window: int) -> np.ndarray:
    """Per entry, the median of the finite ``value`` of the entries with the same ``key`` whose frame lies
    within +- ``window`` of its own; NaN where there is none. key, frame [E] integers (one entry per
    (key, frame)), value [E]."""
    order = np.lexsort((frame, key))
    k, f, v = key[order], frame[order], value[order]
    span = int(f.max() - f.min()) + 2 * window + 2 if len(f) else 1
    pos = k.astype(np.int64) * span + (f - (f.min() if len(f) else 0))  # increasing, one key's frames together
    lo = np.searchsorted(pos, pos - window, "left")
    hi = np.searchsorted(pos, pos + window, "right")
    idx = lo[:, None] + np.arange(2 * window + 1)[None]
    inside = idx < hi[:, None]
    vals = np.where(inside, v[np.minimum(idx, len(v) - 1)], np.nan)
    vals[~np.isfinite(vals)] = np.nan
    out = np.full(len(v), np.nan)
    has = np.isfinite(vals).any(1)
    out[has] = np.nanmedian(vals[has], axis=1)
    result = np.empty_like(out)
    result[order] = out
    return result


def smoothed_costs(raw: dict, owner: dict, window: int) -> dict:
    """{(cam_a, cam_b, frame): [Pa x Pb]}: each raw cost replaced by the median of the finite raw costs of
    the same two tracklets over frames f - window .. f + window; inf where the raw cost is not finite."""
    if window <= 0:
        return raw
    out = {key: np.full(c.shape, np.inf) for key, c in raw.items()}
    by_pair: dict[tuple[str, str], list] = {}
    for (cam_a, cam_b, f), c in raw.items():
        by_pair.setdefault((cam_a, cam_b), []).append((f, c))
    for (cam_a, cam_b), entries in by_pair.items():
        rows = []
        for f, c in entries:
            ta = np.array([owner[(cam_a, f, d)] for d in range(c.shape[0])], dtype=np.int64)
            tb = np.array([owner[(cam_b, f, d)] for d in range(c.shape[1])], dtype=np.int64)
            da, db = np.meshgrid(np.arange(c.shape[0]), np.arange(c.shape[1]), indexing="ij")
            rows.append((np.full(c.size, f), da.ravel(), db.ravel(), ta[da.ravel()], tb[db.ravel()], c.ravel()))
        if not any(len(r[0]) for r in rows):
            continue
        f, da, db, ta, tb, c = (np.concatenate(col) for col in zip(*rows))
        key = ta * (int(tb.max()) + 1) + tb
        med = windowed_median(key, f, c, window)
        ok = np.isfinite(c) & np.isfinite(med)
        for fi, a, b, m in zip(f[ok], da[ok], db[ok], med[ok]):
            out[(cam_a, cam_b, int(fi))][a, b] = m
    return out


def group_frame(nodes: list[tuple[str, int]], cost: np.ndarray, match_threshold_px: float,
                link_threshold_px: float) -> list[list[int]]:
    """Group the detections of one frame across cameras.

    nodes: [(camera, detection)] N entries; cost: [N x N] symmetric cross-view cost (px), inf
    where unknown (same camera, no geometry, no shared joints).
    Average-linkage agglomeration under the source constraint: two groups merge when they
    share no camera, the mean of their finite cross costs is below ``match_threshold_px`` and
    every finite cross cost is below ``link_threshold_px`` (cycle consistency); the pair with the
    lowest mean first (ties: the pair whose first members come first).
    Returns groups (lists of node indices) with >= 2 cameras, each sorted.
    """
    n = len(nodes)
    cost = np.asarray(cost, float)
    finite = np.isfinite(cost)
    total = np.where(finite, cost, 0.0)
    count = finite.astype(float)
    worst = np.where(finite, cost, -np.inf)
    cam_names = sorted({c for c, _ in nodes})
    cam_of = np.array([cam_names.index(c) for c, _ in nodes], dtype=int)
    clash = cam_of[:, None] == cam_of[None, :]   # the two groups hold a detection of one camera
    members = [[i] for i in range(n)]
    active = np.ones(n, bool)
    upper = np.triu(np.ones((n, n), bool), 1)
    while True:
        ok = upper & active[:, None] & active[None, :] & ~clash & (count > 0) & (worst < link_threshold_px)
        mean = np.where(ok, total / np.maximum(count, 1), np.inf)
        flat = int(np.argmin(mean)) if n else 0
        if not n or not mean.flat[flat] < match_threshold_px:
            break
        i, j = divmod(flat, n)
        for m in (total, count):
            m[i] += m[j]
            m[:, i] += m[:, j]
        worst[i] = np.maximum(worst[i], worst[j])
        worst[:, i] = np.maximum(worst[:, i], worst[:, j])
        clash[i] |= clash[j]
        clash[:, i] |= clash[:, j]
        members[i] = sorted(members[i] + members[j])
        active[j] = False
    return [members[i] for i in np.flatnonzero(active) if len(members[i]) >= 2]


def group_frames(poses, geometries, raw, owner, conf):
    """Per frame, the groups of detections across cameras ({frame: [[(camera, det)]]}) and the votes for
    tracklet links they cast ({((cam, k), (cam, k)): frames grouped together})."""
    smooth = smoothed_costs(raw, owner, conf["temporal_window"])
    groups_by_frame: dict[int, list[list[tuple[str, int]]]] = {}
    votes: dict = {}
    for f in sorted({f for frames in poses.values() for f in frames}):
        nodes = [(cam, d) for cam in poses if f in poses[cam] for d in range(len(poses[cam][f]))]
        start, offset = {}, 0
        for cam in poses:
            if f in poses[cam]:
                start[cam], offset = offset, offset + len(poses[cam][f])
        cost = np.full((len(nodes), len(nodes)), np.inf)
        for cam_a, cam_b in geometries:
            c = smooth.get((cam_a, cam_b, f))
            if c is None:
                continue
            sa, sb = start[cam_a], start[cam_b]
            cost[sa:sa + c.shape[0], sb:sb + c.shape[1]] = c
            cost[sb:sb + c.shape[1], sa:sa + c.shape[0]] = c.T
        groups = [[nodes[i] for i in g] for g in group_frame(nodes, cost, conf["match_threshold_px"],
                                                            conf["link_threshold_px"])]
        groups_by_frame[f] = groups
        for g in groups:
            members = sorted((cam, owner[(cam, f, d)]) for cam, d in g)
            for ta, tb in itertools.combinations(members, 2):
                votes[(ta, tb)] = votes.get((ta, tb), 0) + 1
    return groups_by_frame, votes


def cluster_tracklets(votes: dict, per_track: dict, min_votes: int) -> dict:
    """Union tracklets (cam, k) into people, strongest votes first, never joining two
    tracklets of one camera that overlap in time. Returns {(cam, k): person index}."""
    parent = {t: t for t in per_track}
    frames_of = {t: {t[0]: set(per_track[t])} for t in per_track}  # root -> {cam: frames}

    def root(t):
        while parent[t] != t:
            parent[t] = parent[parent[t]]
            t = parent[t]
        return t

    for (ta, tb), n in sorted(votes.items(), key=lambda kv: (-kv[1], kv[0])):
        if n < min_votes:
            break
        ra, rb = root(ta), root(tb)
        if ra == rb:
            continue
        fa, fb = frames_of[ra], frames_of[rb]
        if any(fa[c] & fb[c] for c in fa.keys() & fb.keys()):
            continue
        parent[rb] = ra
        for c, fr in fb.items():
            fa.setdefault(c, set()).update(fr)
        del frames_of[rb]
    roots = sorted({root(t) for t in per_track})
    index = {r: k for k, r in enumerate(roots)}
    return {t: index[root(t)] for t in per_track}


def assign_ids(poses, groups_by_frame, person_of, owner):
    """Each frame's groups take the person id of their tracklets (Hungarian assignment on the votes);
    ids renumbered 0..K-1 by first appearance. Returns (ids, groups, fresh groups)."""
    next_id = max(person_of.values(), default=-1) + 1
    ids = {(cam, f): np.full(len(pf), -1, dtype=int) for cam, frames in poses.items()
           for f, pf in frames.items()}
    num_groups = num_fresh = 0
    for f, groups in groups_by_frame.items():
        if not groups:
            continue
        num_groups += len(groups)
        people = sorted({person_of[(cam, owner[(cam, f, d)])] for g in groups for cam, d in g})
        support = np.zeros((len(groups), len(people)))
        for gi, g in enumerate(groups):
            for cam, d in g:
                support[gi, people.index(person_of[(cam, owner[(cam, f, d)])])] += 1
        rows, cols = linear_sum_assignment(-support)
        gid = {r: people[c] for r, c in zip(rows, cols) if support[r, c] > 0}
        for gi, g in enumerate(groups):
            if gi not in gid:
                gid[gi], next_id, num_fresh = next_id, next_id + 1, num_fresh + 1
            for cam, d in g:
                ids[(cam, f)][d] = gid[gi]
    # renumber 0..K-1 by first appearance so ids do not depend on tracklet numbering
    order = {}
    for key in sorted(ids, key=lambda k: (k[1], k[0])):
        for v in ids[key]:
            if v >= 0 and v not in order:
                order[v] = len(order)
    ids = {k: np.array([order.get(v, -1) for v in arr], dtype=int) for k, arr in ids.items()}
    return ids, num_groups, num_fresh
