"""Which camera pairs get a geometry, in which order (the camera graph), and one pair's geometry from the
tracklet-pair RANSAC or from labelled correspondences (``geometric.estimate_pair_geometries``).

With many cameras most pairs are not needed: the grouping works through chains of pairs. Pairs are tried
strongest first (most joint correspondences); with ``pair_graph_degree`` = k a pair is tried only while
one of its cameras has fewer than k geometries, then only to join disconnected parts of the graph.
Pure: no I/O. Deterministic.
"""
from __future__ import annotations

import itertools
import logging
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from pme_sfm.threads import num_threads
from pme_sfm.matching.tracklet_ransac import (TrackletPairGeometry, _collect, _fit_pair, _hypotheses,
                                              _labelled_pairs)

logger = logging.getLogger(__name__)


def estimate_all(cameras, poses, tracks, conf, norm, labels=None, previous=None):
    """``geometric.estimate_pair_geometries`` on a checked ``conf`` and normalised keypoints ``norm``.

    Camera pairs sharing no tracklet pair (or labelled person) are skipped. The others are tried
    strongest first (most joint correspondences); with ``conf["pair_graph_degree"]`` = k a pair is
    only tried while one of its cameras has fewer than k geometries, and then pairs joining
    disconnected parts of the camera graph (a spanning set of strong pairs, not all C(C-1)/2).
    previous: {(cam_a, cam_b): TrackletPairGeometry} of an earlier round; with labels, a pair whose
    labelled correspondences did not change keeps its geometry (the others are estimated afresh).
    """
    names = [c for c in cameras if c in poses]
    candidates = []
    for cam_a, cam_b in itertools.combinations(names, 2):
        if labels is not None:
            corr = _collect(cam_a, cam_b, None, norm, conf, _labelled_pairs(cam_a, cam_b, poses, labels))
        else:
            corr = _collect(cam_a, cam_b, tracks, norm, conf)
        if corr is None:
            logger.debug("cameras %s-%s: no common tracklets", cam_a, cam_b)
            continue
        candidates.append((len(corr.xa), cam_a, cam_b, corr))
    candidates.sort(key=lambda c: -c[0])  # stable: camera order among equals
    degree = conf.get("pair_graph_degree")
    out: dict = {}
    count = {c: 0 for c in names}
    component = {c: c for c in names}

    def root(c):
        while component[c] != c:
            c = component[c]
        return c

    def needed(phase, cam_a, cam_b):
        # monotone: a pair not needed now stays unneeded as geometries are added (counts only grow,
        # components only merge), so deciding again when its turn comes gives the sequential order's answer
        if (cam_a, cam_b) in tried:
            return False
        if degree is not None and phase == "degree" and min(count[cam_a], count[cam_b]) >= degree:
            return False
        return not (phase == "connect" and root(cam_a) == root(cam_b))

    def estimate(cam_a, cam_b, corr):
        return _estimate_pair(cameras, cam_a, cam_b, corr, conf, labels is not None,
                              (previous or {}).get((cam_a, cam_b)))

    tried = set()
    threads = num_threads(conf.get("threads"))
    # OpenCV's RANSAC and USAC are deterministic per call and release the GIL: the next pairs are
    # estimated ahead in threads, each result taken in the sequential order (the same geometries)
    pool = ThreadPoolExecutor(max_workers=threads)
    try:
        for phase in ("degree", "connect"):
            ahead = deque()
            queue = iter(candidates)
            while True:
                while len(ahead) < threads:
                    cand = next(queue, None)
                    if cand is None:
                        break
                    if needed(phase, cand[1], cand[2]):
                        ahead.append((cand, pool.submit(estimate, *cand[1:])))
                if not ahead:
                    break
                (_, cam_a, cam_b, _), future = ahead.popleft()
                if not needed(phase, cam_a, cam_b):
                    future.cancel()
                    continue
                tried.add((cam_a, cam_b))
                geom = future.result()
                if geom is None:
                    logger.debug("cameras %s-%s: no consistent epipolar geometry", cam_a, cam_b)
                    continue
                out[(cam_a, cam_b)] = geom
                count[cam_a] += 1
                count[cam_b] += 1
                component[root(cam_a)] = root(cam_b)
            if degree is None:
                break
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # on an error or Ctrl-C: no queued work left running
    logger.info("pair geometries: %d of %d camera pairs tried, %d found", len(tried), len(candidates), len(out))
    return {pair: out[pair] for pair in itertools.combinations(names, 2) if pair in out}


def _estimate_pair(cameras, cam_a, cam_b, corr, conf, labelled: bool, previous) -> TrackletPairGeometry | None:
    if labelled and previous is not None and previous.correspondence_key == corr.key:
        return previous  # the same correspondences as in the previous round: the same geometry
    if labelled:
        # The labelled correspondences are trusted: one hypothesis made of all of them. OpenCV's RANSAC as
        # before: on pizza (one instant, ~40 correspondences per pair) USAC's fits, or a start from the
        # previous round's E, end in other matches that leave a camera unregistered.
        pair_conf = {**conf, "min_agreeing_pairs": 1}  # one labelled person can suffice
        hyps = [(tuple(range(len(corr.pairs))), np.arange(len(corr.xa)))]
        geom = _fit_pair(cameras[cam_a], cameras[cam_b], corr, pair_conf, hyps, method="ransac")
    else:
        geom = _fit_pair(cameras[cam_a], cameras[cam_b], corr, conf, _hypotheses(corr, conf))
    if geom is not None:
        logger.debug("cameras %s-%s: %d agreeing pairs, %d inlier joints (%.0f%%)", cam_a, cam_b,
                     geom.num_inlier_pairs, geom.num_inliers, 100 * geom.inlier_ratio)
    return geom
