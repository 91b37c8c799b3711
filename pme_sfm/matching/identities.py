"""Global person ids over time from per-frame clusters (no I/O).

Each frame is clustered on its own, so cluster labels mean nothing across frames. Long
single-view tracklets carry identity through time:

1. Two tracklets of different cameras vote for each other in every frame where one
   cluster holds both. Tracklet pairs with at least ``min_votes`` votes and agreeing in at
   least ``min_agreement`` of the frames where both were matched are joined, strongest first,
   unless the join would put two tracklets of one camera that overlap in time into one person.
   (Offline and order-free: one wrong frame cannot re-label a tracklet.)
2. Each frame's clusters take, by the Hungarian algorithm on their members' votes, the
   person of their tracklets; a cluster whose people are all taken gets a fresh id.
Ids are renumbered 0, 1, ... in order of first appearance.
3. (``join_split_identities``, option ``identity_join_tracklets``) Ids that one tracklet holds and that are
   (almost) never in one frame together are joined: a person whose ids take turns, or who comes back under
   a new id.
4. (``merge_split_identities``, with appearance) A person whose tracklets all break at one moment comes
   back under a new id; ids whose mean re-ID features agree and that never share a view (camera and frame)
   are joined, most similar first.
"""
from __future__ import annotations

import itertools
import logging
from collections import defaultdict

import numpy as np
from scipy.optimize import linear_sum_assignment

logger = logging.getLogger(__name__)


def link_identities(labels: dict[int, np.ndarray], tracklets: dict[int, np.ndarray],
                    groups: dict[int, np.ndarray] | None = None, min_votes: int = 2,
                    min_agreement: float = 0.5) -> dict[int, np.ndarray]:
    """Global ids per frame.

    labels: {frame: [N_f] per-frame cluster label per sample, -1 = unmatched}.
    tracklets: {frame: [N_f] tracklet id per sample (unique over cameras), -1 = none}.
    groups: {frame: [N_f] camera per sample}; needed to refuse joining two tracklets of one
        camera seen in the same frame (None = a tracklet id never repeats within a frame,
        so only same-frame co-occurrence is checked).
    Returns {frame: [N_f] global id per sample, -1 where the label is -1}.
    """
    votes, matched_both, frames_of, camera_of = _tracklet_votes(labels, tracklets, groups)
    edges = sorted(((v, key) for key, v in votes.items()
                    if v >= min_votes and v >= min_agreement * matched_both[key]),
                   key=lambda e: (-e[0], e[1]))
    root = _join_tracklets(edges, frames_of, camera_of)
    fresh = itertools.count(-2, -1)  # temporary ids of clusters left without a person, renumbered below
    out, count = _renumbered({f: _frame_ids(labels[f], tracklets[f], root, fresh) for f in sorted(labels)})
    logger.debug("linked %d frames into %d identities (%d tracklet links)", len(out), count, len(edges))
    return out


def _renumbered(gids: dict[int, np.ndarray]) -> tuple[dict[int, np.ndarray], int]:
    """Ids renumbered 0, 1, ... in order of first appearance (frames in order; -1 stays) -> (ids, count)."""
    renumber: dict[int, int] = {}
    out = {f: np.array([renumber.setdefault(int(g), len(renumber)) if g != -1 else -1 for g in gids[f]],
                       dtype=int) for f in sorted(gids)}
    return out, len(renumber)


def join_split_identities(gids: dict[int, np.ndarray], tracklets: dict[int, np.ndarray],
                          groups: dict[int, np.ndarray] | None, min_tracklets: int = 1,
                          max_shared: float = 0.05, min_shared_allowed: int = 2) -> dict[int, np.ndarray]:
    """Step 3: ids that one tracklet holds and that are (almost) never in one frame together are one person.

    Step 1 joins tracklets pair by pair and refuses a join that would put two overlapping tracklets of one
    camera together, and step 2 hands out a person per frame, so one person can end up with two ids that
    take turns from frame to frame, or with a new id after a moment where their tracklets broke apart. A
    tracklet (one camera, continuous in time) whose detections hold both ids is evidence for one person; two
    people are in one frame together wherever both are seen, which a tracker's id switch between them also
    shows. So ids are joined, most shared tracklets first, when at least ``min_tracklets`` tracklets hold
    both and the joined groups share at most max(``min_shared_allowed``, ``max_shared`` x the frames where
    their time spans overlap) frames (a frame's cluster split in two). Each join is checked on the whole
    groups, not pair by pair. Where a camera then holds the joined id twice in a frame, those detections
    become -1. gids: ``link_identities``' output. Returns ids renumbered 0, 1, ... by first appearance."""
    frames = sorted(gids)
    if not frames:
        return gids
    trk_all = np.concatenate([np.asarray(tracklets[f], int) for f in frames])
    gid_all = np.concatenate([np.asarray(gids[f], int) for f in frames])
    frame_all = np.repeat(frames, [len(gids[f]) for f in frames])
    keep = (trk_all >= 0) & (gid_all >= 0)
    carried = np.unique(np.c_[trk_all[keep], gid_all[keep]], axis=0)  # (tracklet, id), once each
    evidence: dict[tuple[int, int], int] = defaultdict(int)
    starts = np.r_[0, np.flatnonzero(np.diff(carried[:, 0])) + 1, len(carried)]
    for lo, hi in zip(starts[:-1], starts[1:]):
        for a, b in itertools.combinations(carried[lo:hi, 1].tolist(), 2):
            evidence[(a, b)] += 1
    candidates = sorted(((-n, a, b) for (a, b), n in evidence.items() if n >= min_tracklets))
    if not candidates:
        return gids
    matched = gid_all >= 0
    seen = {int(i): np.unique(frame_all[matched & (gid_all == i)]) for i in np.unique(gid_all[matched])}
    root = {i: i for i in seen}

    def find(i: int) -> int:
        while root[i] != i:
            i = root[i]
        return i

    for _, a, b in candidates:
        ra, rb = find(a), find(b)
        if ra == rb:
            continue
        fa, fb = seen[ra], seen[rb]
        overlap = max(0, min(fa[-1], fb[-1]) - max(fa[0], fb[0]) + 1)
        shared = np.intersect1d(fa, fb, assume_unique=True).size
        if shared > max(min_shared_allowed, max_shared * overlap):
            continue  # seen together: two people (or the groups mix two already)
        keep_id, gone = min(ra, rb), max(ra, rb)
        root[gone] = keep_id
        seen[keep_id] = np.union1d(fa, fb)
    rename = {i: find(i) for i in seen}
    if all(i == r for i, r in rename.items()):
        return gids
    out = {}
    for f in frames:
        new = np.array([rename[int(g)] if g >= 0 else -1 for g in gids[f]], dtype=int)
        cams = np.asarray(groups[f]) if groups is not None else np.arange(len(new))
        pairs = np.c_[cams, new][new >= 0]
        uniq, counts = np.unique(pairs, axis=0, return_counts=True)
        for cam, g in uniq[counts > 1]:
            new[(cams == cam) & (new == g)] = -1  # one camera, one person: which detection is right is unknown
        out[f] = new
    out, count = _renumbered(out)
    logger.debug("joined split identities: %d -> %d", len(seen), count)
    return out


def _tracklet_votes(labels, tracklets, groups):
    """For each pair of tracklets of different cameras: the frames both were matched in, and the frames
    they were in one cluster; each tracklet's frames and camera."""
    votes: dict[tuple[int, int], int] = defaultdict(int)
    matched_both: dict[tuple[int, int], int] = defaultdict(int)
    frames_of: dict[int, set[int]] = defaultdict(set)  # tracklet -> frames (for conflicts)
    camera_of: dict[int, int] = {}
    low, high, same = [], [], []  # per frame: the tracklets of each cross-camera pair, in one cluster or not
    for f in sorted(labels):
        lab = np.asarray(labels[f], dtype=int)
        trk = np.asarray(tracklets[f], dtype=int)
        if trk.shape != lab.shape:
            raise ValueError(f"frame {f}: {lab.shape=} but {trk.shape=}; expected the same.")
        grp = np.asarray(groups[f]) if groups is not None else np.arange(len(lab))
        for t, g in zip(trk, grp):
            if t >= 0:
                frames_of[int(t)].add(f)
                camera_of[int(t)] = int(g)
        m = np.flatnonzero((lab >= 0) & (trk >= 0))
        a, b = (m[i] for i in np.triu_indices(len(m), 1))  # every pair of matched samples, once
        other = grp[a] != grp[b]
        a, b = a[other], b[other]
        low.append(np.minimum(trk[a], trk[b]))
        high.append(np.maximum(trk[a], trk[b]))
        same.append(lab[a] == lab[b])
    if low:
        low, high, same = np.concatenate(low), np.concatenate(high), np.concatenate(same)
        pairs, where = np.unique(np.c_[low, high], axis=0, return_inverse=True)
        where = where.ravel()
        both = np.bincount(where, minlength=len(pairs))
        agree = np.bincount(where, weights=same, minlength=len(pairs)).astype(int)
        for (t, u), n, v in zip(pairs.tolist(), both.tolist(), agree.tolist()):
            matched_both[(t, u)] = n
            votes[(t, u)] = v
    return votes, matched_both, frames_of, camera_of


def _join_tracklets(edges, frames_of, camera_of):
    """Union of tracklets along ``edges`` (strongest first), never two overlapping tracklets of one camera;
    returns ``root(tracklet) -> person``."""
    parent: dict[int, int] = {t: t for t in frames_of}
    occupied: dict[int, dict[int, set[int]]] = {t: {camera_of[t]: set(frames_of[t])} for t in frames_of}

    def root(t: int) -> int:
        while parent[t] != t:
            parent[t] = parent[parent[t]]
            t = parent[t]
        return t

    for _, (a, b) in edges:
        ra, rb = root(a), root(b)
        if ra == rb:
            continue
        occ_a, occ_b = occupied[ra], occupied[rb]
        if any(cam in occ_a and occ_a[cam] & frames for cam, frames in occ_b.items()):
            continue
        parent[rb] = ra
        for cam, frames in occ_b.items():
            occ_a.setdefault(cam, set()).update(frames)
        del occupied[rb]
    return root


def _frame_ids(labels_f, tracklets_f, root, fresh) -> np.ndarray:
    """One frame's clusters take their tracklets' person (Hungarian on shared samples); clusters left
    without one get temporary negative ids < -1 (renumbered by the caller)."""
    lab = np.asarray(labels_f, dtype=int)
    trk = np.asarray(tracklets_f, dtype=int)
    gids = np.full(len(lab), -1, dtype=int)
    clusters = np.unique(lab[lab >= 0])
    person = np.array([root(int(t)) if t >= 0 else -1 for t in trk])
    cands = np.unique(person[(lab >= 0) & (person >= 0)])
    assigned = np.full(len(clusters), -1, dtype=int)
    if len(clusters) and len(cands):
        v = np.array([[np.sum((lab == c) & (person == p)) for p in cands] for c in clusters])
        rows, cols = linear_sum_assignment(-v)
        for r, c in zip(rows, cols):
            if v[r, c] > 0:
                assigned[r] = cands[c]
    for ci, c in enumerate(clusters):
        if assigned[ci] < 0:
            assigned[ci] = next(fresh)
        gids[lab == c] = assigned[ci]
    return gids


def merge_split_identities(ids: dict[tuple[str, int], np.ndarray], table: np.ndarray,
                           rows: dict[tuple[str, int], np.ndarray], min_similarity: float,
                           max_shared_views: float = 0.01) -> tuple[dict[tuple[str, int], np.ndarray], int]:
    """Join the ids that are one person seen apart in time: cosine similarity of their mean features
    >= ``min_similarity``, and hardly a (camera, frame) holding both: at most ``max_shared_views`` of the
    smaller one's views (one person is one detection per view; a shared view is a frame's matching error,
    and its detections of the joined id become -1). Pairs are joined most similar first, each join
    checked against all views of both sides.

    ids: {(camera, frame): [P] id per detection, -1 = none}; table, rows: the detections' features
    (``track_features.track_feature_table``: detection d of a view has feature table[rows[view][d]]).
    Returns (ids with the joined ones renamed to the smallest of them, number of joins)."""
    id_list, row_list, view_list = [], [], []
    for v, (key, labels) in enumerate(sorted(ids.items())):
        matched = np.flatnonzero(labels >= 0)
        if not len(matched):
            continue
        id_list.append(labels[matched]); row_list.append(rows[key][matched]); view_list.append(np.full(len(matched), v))
    if not id_list:
        return ids, 0
    id_of, row_of, view_of = np.concatenate(id_list), np.concatenate(row_list), np.concatenate(view_list)
    order = np.unique(id_of)
    if len(order) < 2:
        return ids, 0
    # each id's mean feature: how often it holds each table row, times the table
    means = np.array([np.bincount(row_of[id_of == i], minlength=len(table)) @ table for i in order])
    means /= np.maximum(np.linalg.norm(means, axis=1, keepdims=True), 1e-12)
    similarity = means @ means.T
    a_idx, b_idx = np.triu_indices(len(order), 1)
    candidates = sorted((-similarity[a, b], int(order[a]), int(order[b])) for a, b in zip(a_idx, b_idx)
                        if similarity[a, b] >= min_similarity)
    root = {int(i): int(i) for i in order}
    seen_in = {int(i): np.unique(view_of[id_of == i]) for i in order}
    joins = 0
    for _, a, b in candidates:
        ra, rb = root[a], root[b]
        shared = np.intersect1d(seen_in[ra], seen_in[rb], assume_unique=True).size
        if ra == rb or shared > max_shared_views * min(len(seen_in[ra]), len(seen_in[rb])):
            continue
        keep, gone = min(ra, rb), max(ra, rb)
        for i, r in root.items():
            if r == gone:
                root[i] = keep
        seen_in[keep] = np.union1d(seen_in[keep], seen_in.pop(gone))
        joins += 1
    if not joins:
        return ids, 0
    rename = np.arange(int(order.max()) + 1)
    for i, r in root.items():
        rename[i] = r
    out = {}
    for key, labels in ids.items():
        new = np.where(labels >= 0, rename[np.maximum(labels, 0)], -1)
        values, counts = np.unique(new[new >= 0], return_counts=True)
        new[np.isin(new, values[counts > 1])] = -1  # a view the joined ids shared: which one is right is unknown
        out[key] = new
    return out, joins
