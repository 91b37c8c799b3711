"""Stage `match`: cross-view person matching (PME, paper Sec. 3.1-3.2) -> identities.jsonl.

```
pme-sfm match SCENE -o OUT [--num-people K] [--track-feature max_sign_voting|...]
              [--no-tracking] [--track-length 10] [--cues auto|appearance|geometry|both]
```
Per camera the detections are cut into short tracks (T frames); each detection is
represented by its track's pooled re-ID feature ("max of sign voting"); per frame the
detections of all cameras are clustered into K people with the size- and
source-constrained multi-step clustering; clusters seen by one camera only are unmatched
(-1); the per-frame clusters are linked into global ids through long single-view tracks.
With appearance and geometry, the pair geometries estimated from the appearance matches
add the epipolar distance to the clustering costs, repeated until the matches are stable.
Without features the appearance-free matcher of ``geometric.match_by_geometry`` is used.

Outputs (OUT/):
- identities.jsonl: {"camera", "frame", "ids"} per (camera, frame), one id per person entry
  in file order, -1 = unmatched; the same person keeps one id over the sequence.
- matching.json: cues used, K and how it was chosen, options, timing, counts.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pme_sfm.atomic import staged_outputs, write_json
from pme_sfm.errors import InputError
from pme_sfm.matching.track_features import TRACK_FEATURE_METHODS
from pme_sfm.options import BOOL, FRACTION, OBJECT, POSITIVE, Number, OneOf, command_line_options, merge_options
from pme_sfm.progress import bar
from pme_sfm.scene import PoseFrame, Scene, load_scene, write_identities

logger = logging.getLogger(__name__)

CUES = ("auto", "appearance", "geometry", "both")

default_conf = {
    "num_people": None,          # K; None = estimated from the per-camera people counts
    "num_people_quantile": 0.5,  # K estimate: this quantile over frames of the max per-camera count
    "track_feature": "max_sign_voting",  # track pooling: max_sign_voting|mean_sign_voting|mean|max|none
    "track_length": 10,          # T, frames per short track (paper: 10); 1 = no tracking
    "cues": "auto",              # auto|appearance|geometry|both; auto = all the scene supports
    "geometry_iterations": 3,    # at most this many appearance+geometry re-matching rounds
    "epipolar_scale_frac": 0.02,  # epipolar distance (fraction of image diagonal) costing 1 unit
    "epipolar_max_cost": 2.0,    # clip of the epipolar cost (outliers should not dominate)
    "geometry_weight": 0.25,     # weight of the epipolar cost against 1/2 squared feature distance
    "n_init": 4,                 # k-means restarts per frame
    "random_state": 0,           # seed of the k-means++ seeding
    "link_min_votes": 2,         # frames two tracklets must share a cluster in to be one person
    "min_confident_joints": 5,   # a detection needs this many joints scoring >= min_joint_score to
    "min_joint_score": 0.3,      #   be matched; fragments and ghosts stay unmatched (-1)
    "min_identity_frames": 3,    # ids seen in fewer frames (a chance cluster) become -1
    "max_people_per_view": 50,   # per camera and frame at most this many detections (most confident
                                 # joints) are matched, the others stay -1 with a warning: bounds
                                 # the per-frame cost (clustering is cubic in the detections)
    "min_pair_inlier_ratio": 0.35,  # a camera whose matched joints fit no other camera's essential matrix
                                 # this well is left unmatched (it shares no one); see
                                 # unmatch_unsupported_cameras
    "geometric": {},             # options of pme_sfm.matching.geometric (its default_conf keys)
    "overwrite": False,          # replace existing outputs
}
option_constraints = {
    "num_people": (Number(1, 1000, integer=True), None),
    "num_people_quantile": Number(0, 1, low_open=True),
    "track_feature": OneOf(tuple(TRACK_FEATURE_METHODS)),
    "track_length": Number(1, 10**4, integer=True),
    "cues": OneOf(CUES),
    "geometry_iterations": Number(0, 100, integer=True),
    "epipolar_scale_frac": Number(0, 1, low_open=True),
    "epipolar_max_cost": POSITIVE,
    "geometry_weight": Number(0, 100),
    "n_init": Number(1, 1000, integer=True),
    "random_state": Number(0, 2**31 - 1, integer=True),
    "link_min_votes": Number(1, 10**6, integer=True),
    "min_confident_joints": Number(0, 17, integer=True),
    "min_joint_score": FRACTION,
    "min_identity_frames": Number(0, 10**6, integer=True),
    "max_people_per_view": Number(1, 1000, integer=True),
    "min_pair_inlier_ratio": FRACTION,
    "geometric": OBJECT,
    "overwrite": BOOL,
}


@dataclass
class FrameSamples:
    """The detections of one frame over all cameras, the samples of one clustering.

    keys: [(camera, person index in that camera's PoseFrame)] per sample.
    groups: [N] camera index per sample (the source constraint).
    X: [N x D] features or None.
    tracklets: [N] id of the sample's long single-view track (for linking), -1 = none.
    """

    frame: int
    keys: list[tuple[str, int]]
    groups: np.ndarray
    X: np.ndarray | None
    tracklets: np.ndarray

    def __len__(self) -> int:
        return len(self.keys)


# ----------------------------------------------------------------------------- helpers (no I/O)

def image_diagonal_px(camera) -> float:
    return float(np.hypot(camera.width, camera.height))


def confident_detections(keypoints: np.ndarray, min_joints: int, min_score: float) -> np.ndarray:
    """[P] True for detections with at least ``min_joints`` joints scoring >= ``min_score``.

    Real people keep most joints above a moderate score; detector fragments and ghosts do not
    (on Shelf's real OpenPose output 5 joints >= 0.3 keeps 99.6% of the GT person views).
    """
    return (np.asarray(keypoints)[..., 2] >= min_score).sum(-1) >= min_joints


def estimate_num_people(scene: Scene, quantile: float = 0.5, min_joints: int = 0,
                        min_score: float = 0.0) -> tuple[int, dict]:
    """K from the data: a quantile (default the median) over frames of the largest per-camera count.

    The largest count of one camera is a lower bound of the people present; the median over
    frames instead of the max ignores the frames where a false detection or fragment adds one
    (on the synthetic presets, 5-10% false detections per camera and frame make the max, and
    even the 0.9-quantile, one too high).
    Returns (K, report with the histogram of the per-frame maxima).
    """
    per_frame = []
    for f in scene.frames:
        counts = [int(confident_detections(frames[f].keypoints, min_joints, min_score).sum())
                  for frames in scene.poses.values() if f in frames]
        per_frame.append(max(counts, default=0))
    per_frame = np.array(per_frame, dtype=int)
    if not len(per_frame) or per_frame.max() == 0:
        return 0, {"method": "estimated", "max_per_camera_histogram": {}}
    k = int(np.ceil(np.quantile(per_frame, quantile) - 1e-9))
    values, counts = np.unique(per_frame, return_counts=True)
    return max(k, 1), {"method": f"estimated: {quantile:g}-quantile over frames of the max "
                                 "per-camera count",
                       "max_per_camera_histogram": {int(v): int(c) for v, c in zip(values, counts)}}


def frame_cluster_bounds(n_samples: int, groups: np.ndarray, num_people: int) -> tuple[int, int, int]:
    """(K_f, min_size, max_size) for one frame, always feasible.

    K_f is K, raised to the largest per-camera count (the source constraint needs one cluster
    per person of a camera), and lowered so every cluster can have two members, but never
    below that count nor above the number of samples. min_size = 2 when feasible, else
    n_samples // K_f; max_size = number of cameras in the frame.
    """
    n_cams = len(np.unique(groups))
    most = int(np.bincount(np.unique(groups, return_inverse=True)[1]).max())
    k = max(min(num_people, n_samples // 2), most)
    k = min(max(k, 1), n_samples)
    min_size = 2 if n_samples >= 2 * k else n_samples // k
    return k, min_size, n_cams


def unmatch_single_camera_clusters(labels: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Clusters whose members all come from one camera are no cross-view match: -1."""
    labels = labels.copy()
    for c in np.unique(labels[labels >= 0]):
        members = labels == c
        if len(np.unique(groups[members])) < 2:
            labels[members] = -1
    return labels


def cluster_frame(samples: FrameSamples, num_people: int, conf: dict,
                  pair_cost: np.ndarray | None = None) -> np.ndarray:
    """Per-frame labels [N] with the multi-step clustering; -1 = unmatched."""
    from pme_sfm.matching.clustering import MultiStepClustering

    n = len(samples)
    if n == 0:
        return np.zeros(0, dtype=int)
    if len(np.unique(samples.groups)) < 2 or num_people < 1:
        return np.full(n, -1, dtype=int)
    k, min_size, max_size = frame_cluster_bounds(n, samples.groups, num_people)
    est = MultiStepClustering(k, min_size=min_size, max_size=max_size, n_init=conf["n_init"],
                              pair_weight=conf["geometry_weight"],
                              random_state=conf["random_state"])
    labels = est.fit_predict(samples.X, groups=samples.groups, pair_cost=pair_cost)
    return unmatch_single_camera_clusters(labels, samples.groups)


def build_tracks(scene: Scene, max_length: int | None) -> dict[str, list]:
    from pme_sfm.matching.tracking import track_camera

    return {cam: track_camera(scene.poses.get(cam, {}), cam, image_diagonal_px(scene.cameras[cam]),
                              max_length=max_length)
            for cam in scene.camera_names if scene.poses.get(cam)}


def build_frame_samples(scene: Scene, features: dict | None,
                        link_tracks: dict[str, list] | None = None, min_joints: int = 0,
                        min_score: float = 0.0) -> list[FrameSamples]:
    """One FrameSamples per frame (cameras in scene order, people in file order), holding the
    detections with ``min_joints`` joints scoring >= ``min_score`` (the others stay -1)."""
    tracklet_of: dict[tuple[str, int, int], int] = {}
    for n, tr in enumerate(t for tracks in (link_tracks or {}).values() for t in tracks):
        for f, d in zip(tr.frames, tr.detections):
            tracklet_of[(tr.camera, f, d)] = n
    cam_index = {c: i for i, c in enumerate(scene.camera_names)}
    out = []
    for f in scene.frames:
        keys, groups, feats = [], [], []
        for cam in scene.camera_names:
            pf = scene.poses.get(cam, {}).get(f)
            if pf is None or not len(pf):
                continue
            keep = np.flatnonzero(confident_detections(pf.keypoints, min_joints, min_score))
            keys += [(cam, int(d)) for d in keep]
            groups += [cam_index[cam]] * len(keep)
            if features is not None:
                feats.append(features[(cam, f)][keep])
        X = np.concatenate(feats) if features is not None and feats else None
        trk = np.array([tracklet_of.get((c, f, d), -1) for c, d in keys], dtype=int)
        out.append(FrameSamples(f, keys, np.array(groups, dtype=int), X, trk))
    return out


def epipolar_pair_cost(scene: Scene, samples: FrameSamples, geometries: dict, conf: dict
                       ) -> np.ndarray:
    """[N x N] clipped, scaled epipolar distance between samples of different cameras; NaN = none."""
    from pme_sfm.matching.geometric import epipolar_cost

    n = len(samples)
    cost = np.full((n, n), np.nan)
    idx: dict[str, list] = {}
    det: dict[str, list] = {}  # person entry of each sample: filtered detections are not samples
    for i, (c, d) in enumerate(samples.keys):
        idx.setdefault(c, []).append(i)
        det.setdefault(c, []).append(d)
    names = list(idx)
    for ai, a in enumerate(names):
        for b in names[ai + 1:]:
            geo, flip = geometries.get((a, b)), False
            if geo is None and (b, a) in geometries:
                geo, flip = geometries[(b, a)], True
            if geo is None:
                continue
            ia, ib = np.array(idx[a]), np.array(idx[b])
            kps_a = scene.poses[a][samples.frame].keypoints[det[a]]
            kps_b = scene.poses[b][samples.frame].keypoints[det[b]]
            d = (epipolar_cost(scene.cameras[b], kps_b, scene.cameras[a], kps_a, geo).T if flip
                 else epipolar_cost(scene.cameras[a], kps_a, scene.cameras[b], kps_b, geo))
            scale = conf["epipolar_scale_frac"] * 0.5 * (image_diagonal_px(scene.cameras[a])
                                                         + image_diagonal_px(scene.cameras[b]))
            d = np.minimum(np.asarray(d, float) / scale, conf["epipolar_max_cost"])
            d[~np.isfinite(d)] = conf["epipolar_max_cost"]
            cost[np.ix_(ia, ib)] = d
            cost[np.ix_(ib, ia)] = d.T
    return cost


def resolve_cues(requested: str, has_features: bool) -> list[str]:
    """The cues to match with: appearance needs the pose files' features, geometry is always there."""
    if requested not in CUES:
        raise InputError(f"cues={requested!r} but expected one of {CUES}")
    want = {"auto": ["appearance", "geometry"], "appearance": ["appearance"],
            "geometry": ["geometry"], "both": ["appearance", "geometry"]}[requested]
    if "appearance" in want and not has_features:
        if requested in ("appearance", "both"):
            raise InputError(f"cues={requested!r} but the scene's pose files carry no "
                             "'feature' (run `pme-sfm detect` with a re-ID model, or use "
                             "--cues geometry)")
        want.remove("appearance")
    return want


def _partition(labels: np.ndarray) -> tuple:
    """A label-permutation-free signature of a clustering."""
    first = {}
    return tuple(first.setdefault(int(v), len(first)) if v >= 0 else -1 for v in labels)


# ----------------------------------------------------------------------------- stage

def merge_conf(config: dict | None) -> dict:
    from pme_sfm.matching import geometric

    conf = merge_options(config, default_conf, "match", option_constraints)
    geometric._config(conf["geometric"])  # its options checked now, not after the appearance rounds
    return conf


def match_scene(scene: Scene, conf: dict, progress: bool = True) -> tuple[dict, dict]:
    """Match the people of a loaded scene. Returns ({(camera, frame): ids [P]}, report).

    Views with more than ``max_people_per_view`` detections are matched on their most confident
    ones; the others stay -1 (a warning says how many)."""
    from threadpoolctl import threadpool_limits

    t_start = time.perf_counter()
    capped, kept = cap_people_per_view(scene, int(conf["max_people_per_view"]), float(conf["min_joint_score"]))
    # one BLAS thread: matching is many small matrix problems, which OpenBLAS threads slow down
    # (an SVD of 2000 x 6: 0.5 ms on one thread, 3-40 ms on two shared cores)
    with threadpool_limits(1, user_api="blas"):
        ids, report = _match_scene(capped, conf, progress)
    report["pair_support"], unsupported = unmatch_unsupported_cameras(
        capped, ids, float(conf["min_pair_inlier_ratio"]), float(conf["min_joint_score"]))
    for cam, ratio in unsupported.items():
        logger.warning("camera %s: its matches with the other cameras fit no two-view geometry (best inlier ratio "
                       "%.2f < min_pair_inlier_ratio %g); it is left unmatched: does it see the same people?",
                       cam, ratio, conf["min_pair_inlier_ratio"])
    if kept:
        dropped = sum(len(scene.poses[c][f]) - len(k) for (c, f), k in kept.items())
        logger.warning("%d view(s) hold more than %d detections; %d of their least confident ones stay "
                       "unmatched (max_people_per_view)", len(kept), conf["max_people_per_view"], dropped)
        for (cam, f), keep in kept.items():
            full = np.full(len(scene.poses[cam][f]), -1, dtype=int)
            full[keep] = ids[(cam, f)]
            ids[(cam, f)] = full
        report["people_per_view_capped"] = {"views": len(kept), "detections_left_unmatched": int(dropped)}
    all_ids = np.concatenate([v for v in ids.values()]) if ids else np.zeros(0, int)
    report["timing"]["total_s"] = time.perf_counter() - t_start
    report["counts"] = {"frames": len(scene.frames), "cameras": len(scene.cameras),
                        "detections": int(len(all_ids)), "matched": int((all_ids >= 0).sum()),
                        "unmatched": int((all_ids < 0).sum()),
                        "identities": int(len(np.unique(all_ids[all_ids >= 0])))}
    return ids, report


def pair_correspondences(scene: Scene, ids: dict[tuple[str, int], np.ndarray], cam_a: str, cam_b: str,
                         min_score: float) -> tuple[np.ndarray, np.ndarray]:
    """Joints [M x 2] of cam_a and cam_b that the same id holds in the same frame (both scoring
    >= ``min_score``)."""
    xy_a, xy_b = [], []
    for f, pf_a in scene.poses.get(cam_a, {}).items():
        pf_b = scene.poses.get(cam_b, {}).get(f)
        ids_a, ids_b = ids.get((cam_a, f)), ids.get((cam_b, f))
        if pf_b is None or ids_a is None or ids_b is None:
            continue
        for da, pid in enumerate(ids_a):
            hits = np.flatnonzero(ids_b == pid) if pid >= 0 else ()
            if len(hits) != 1:
                continue
            ka, kb = pf_a.keypoints[da], pf_b.keypoints[hits[0]]
            ok = (ka[:, 2] >= min_score) & (kb[:, 2] >= min_score)
            xy_a.append(ka[ok, :2])
            xy_b.append(kb[ok, :2])
    if not xy_a:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.concatenate(xy_a), np.concatenate(xy_b)


def unmatch_unsupported_cameras(scene: Scene, ids: dict[tuple[str, int], np.ndarray], min_inlier_ratio: float,
                                min_score: float, max_points: int = 2000, noise_px: float = 3.0
                                ) -> tuple[dict[str, float], dict[str, float]]:
    """Leave unmatched (-1, in place) the cameras whose matches fit no two-view geometry.

    Matching makes clusters of 2..N members whatever the cameras see: two cameras that share no
    person still get "matches". The joints of true matches fit an essential matrix (inlier ratios
    0.43-0.99 on pose2sim, Shelf, pizza and the synthetic scenes); those of people who are not the
    same fit one at 0.18-0.79, so this catches only some such cameras (the reconstruction's rigidity
    check catches the rest, docs/reliability.md). A camera none of whose pairs reaches
    ``min_inlier_ratio`` is unmatched. Returns ({"a-b": inlier ratio}, {unmatched camera: its best ratio}).
    """
    from pme_sfm.geometry import estimate_essential

    cams = [c for c in scene.camera_names if c in scene.poses]
    ratios: dict[str, float] = {}
    best = {c: None for c in cams}
    for i, a in enumerate(cams):
        for b in cams[i + 1:]:
            xy_a, xy_b = pair_correspondences(scene, ids, a, b, min_score)
            if len(xy_a) < 15:
                continue
            if len(xy_a) > max_points:  # evenly spread: RANSAC time grows with the points
                keep = np.linspace(0, len(xy_a) - 1, max_points).astype(int)
                xy_a, xy_b = xy_a[keep], xy_b[keep]
            geo = estimate_essential(scene.cameras[a], scene.cameras[b], xy_a, xy_b, 3.0 * noise_px)
            ratio = 0.0 if geo is None else float(geo.inliers.mean())
            ratios[f"{a}-{b}"] = round(ratio, 3)
            for c in (a, b):
                best[c] = ratio if best[c] is None else max(best[c], ratio)
    unsupported = {c: r for c, r in best.items() if r is not None and r < min_inlier_ratio}
    for (cam, f), v in ids.items():
        if cam in unsupported:
            v[:] = -1
    return ratios, unsupported


def cap_people_per_view(scene: Scene, limit: int, min_joint_score: float
                        ) -> tuple[Scene, dict[tuple[str, int], np.ndarray]]:
    """The scene with at most ``limit`` detections per camera and frame (those with the most joints
    scoring >= ``min_joint_score``, then the highest total score), and for each capped view the
    indices of the kept entries in file order. The scene itself is returned when nothing is capped."""
    kept: dict[tuple[str, int], np.ndarray] = {}
    poses = {}
    for cam, frames in scene.poses.items():
        poses[cam] = dict(frames)
        for f, pf in frames.items():
            if len(pf) <= limit:
                continue
            scores = pf.keypoints[..., 2]
            order = np.lexsort((-scores.sum(1), -(scores >= min_joint_score).sum(1)))
            keep = np.sort(order[:limit])
            kept[(cam, f)] = keep
            poses[cam][f] = PoseFrame(pf.keypoints[keep], None if pf.features is None else pf.features[keep])
    if not kept:
        return scene, {}
    return Scene(root=scene.root, cameras=scene.cameras, poses=poses), kept


def _match_scene(scene: Scene, conf: dict, progress: bool = True) -> tuple[dict, dict]:
    from pme_sfm.matching.identities import link_identities
    from pme_sfm.matching.track_features import detection_track_features

    from pme_sfm.matching import geometric

    cues = resolve_cues(conf["cues"], scene.has_features)
    report: dict = {"cues": cues}

    if conf["num_people"] is not None:
        k, k_report = int(conf["num_people"]), {"method": "given (num_people)"}
    else:
        k, k_report = estimate_num_people(scene, float(conf["num_people_quantile"]),
                                          int(conf["min_confident_joints"]),
                                          float(conf["min_joint_score"]))
    report["num_people"] = k
    report["num_people_source"] = k_report
    logger.info("matching with %s; K = %d (%s)", "+".join(cues), k, k_report["method"])

    method = conf["track_feature"]
    track_length = int(conf["track_length"])
    tracking = method != "none" and track_length > 1
    t0 = time.perf_counter()
    link_tracks = build_tracks(scene, max_length=None)
    short_tracks = build_tracks(scene, max_length=track_length) if tracking else {}
    report["tracking"] = {"enabled": tracking, "track_length": track_length if tracking else 1,
                          "track_feature": method if tracking else "none",
                          "num_short_tracks": sum(map(len, short_tracks.values())),
                          "num_link_tracks": sum(map(len, link_tracks.values()))}
    timing = {"tracking_s": time.perf_counter() - t0}

    ids: dict[tuple[str, int], np.ndarray] = {}
    if "appearance" not in cues:
        t0 = time.perf_counter()
        # The geometric matcher makes its own long tracklets (its tracking options).
        result = geometric.match_by_geometry(scene.cameras, scene.poses, config=conf["geometric"])
        ids = {key: np.asarray(v, dtype=int) for key, v in result.ids.items()}
        report["num_pair_geometries"] = len(result.geometries)
        report["geometry_info"] = result.info
        timing["geometry_matching_s"] = time.perf_counter() - t0
    else:
        features = detection_track_features(
            scene.poses, [t for ts in short_tracks.values() for t in ts], method if tracking else "none")
        samples = [s for s in build_frame_samples(scene, features, link_tracks,
                                                  int(conf["min_confident_joints"]),
                                                  float(conf["min_joint_score"])) if len(s)]
        t0 = time.perf_counter()
        per_frame_ms = []
        labels = {}
        for s in bar(samples, progress, desc="matching frames", unit="frame"):
            t1 = time.perf_counter()
            labels[s.frame] = cluster_frame(s, k, conf)
            per_frame_ms.append(1e3 * (time.perf_counter() - t1))
        timing["clustering_s"] = time.perf_counter() - t0
        timing["clustering_ms_per_frame_median"] = float(np.median(per_frame_ms)) if per_frame_ms else 0.0
        gids = link_identities(labels, {s.frame: s.tracklets for s in samples},
                               {s.frame: s.groups for s in samples}, int(conf["link_min_votes"]))
        ids = _to_ids(samples, gids, scene)

        if "geometry" in cues:
            t0 = time.perf_counter()
            rounds = 0
            for rounds in range(1, int(conf["geometry_iterations"]) + 1):
                geometries = geometric.estimate_pair_geometries(scene.cameras, scene.poses, link_tracks,
                                                                config=conf["geometric"], labels=ids)
                changed = 0
                new_labels = {}
                for s in bar(samples, progress, desc=f"re-matching with geometry ({rounds})", unit="frame"):
                    pc = epipolar_pair_cost(scene, s, geometries, conf)
                    new_labels[s.frame] = cluster_frame(s, k, conf, pair_cost=pc)
                    changed += _partition(new_labels[s.frame]) != _partition(labels[s.frame])
                labels = new_labels
                gids = link_identities(labels, {s.frame: s.tracklets for s in samples},
                                       {s.frame: s.groups for s in samples},
                                       int(conf["link_min_votes"]))
                ids = _to_ids(samples, gids, scene)
                logger.info("geometry round %d: %d pair geometries, %d frames changed", rounds,
                            len(geometries), changed)
                if changed == 0:
                    break
            report["geometry_rounds"] = rounds
            report["num_pair_geometries"] = len(geometries)
            timing["geometry_s"] = time.perf_counter() - t0

    ids, report["short_lived_ids_dropped"] = drop_short_lived_ids(
        ids, min(int(conf["min_identity_frames"]), len(scene.frames)))
    # Every (camera, frame) of the scene gets a line, also frames with nobody.
    for cam, frames in scene.poses.items():
        for f, pf in frames.items():
            ids.setdefault((cam, f), np.full(len(pf), -1, dtype=int))
    report["timing"] = timing
    return ids, report


def drop_short_lived_ids(ids: dict[tuple[str, int], np.ndarray], min_frames: int
                         ) -> tuple[dict[tuple[str, int], np.ndarray], int]:
    """Unmatch ids seen in fewer than ``min_frames`` frames and number the rest 0, 1, ...
    by first appearance. Returns (ids, number of ids dropped)."""
    frames_of: dict[int, set] = {}
    for (_, f), v in ids.items():
        for i in v[v >= 0]:
            frames_of.setdefault(int(i), set()).add(f)
    kept = sorted((min(fs), i) for i, fs in frames_of.items() if len(fs) >= min_frames)
    new_id = {i: n for n, (_, i) in enumerate(kept)}
    out = {key: np.array([new_id.get(int(i), -1) for i in v], dtype=int) for key, v in ids.items()}
    return out, len(frames_of) - len(kept)


def _to_ids(samples: list[FrameSamples], gids: dict[int, np.ndarray], scene: Scene) -> dict:
    ids: dict[tuple[str, int], np.ndarray] = {}
    for s in samples:
        for (cam, d), g in zip(s.keys, gids[s.frame]):
            if (cam, s.frame) not in ids:
                ids[(cam, s.frame)] = np.full(len(scene.poses[cam][s.frame]), -1, dtype=int)
            ids[(cam, s.frame)][d] = g
    return ids


def main(scene_dir: str | Path, out_dir: str | Path, config: dict | None = None) -> Path:
    """Match the people of SCENE; writes OUT/identities.jsonl and OUT/matching.json."""
    conf = merge_conf(config)
    out_dir = Path(out_dir)
    out = out_dir / "identities.jsonl"
    scene = load_scene(scene_dir)
    with staged_outputs(out_dir, overwrite=conf["overwrite"], last=("identities.jsonl",),
                        inputs=[scene_dir], expected=["identities.jsonl", "matching.json"]) as tmp:
        ids, report = match_scene(scene, conf)
        report["options"] = {k: v for k, v in conf.items() if k != "overwrite"}
        report["scene"] = str(Path(scene_dir))
        write_json(tmp / "matching.json", report)
        write_identities(tmp / "identities.jsonl", ids)
    c = report["counts"]
    logger.info("matched %d of %d detections into %d identities in %.1f s -> %s", c["matched"],
                c["detections"], c["identities"], report["timing"]["total_s"], out)
    return out


# ----------------------------------------------------------------------------- CLI

def add_arguments(parser) -> None:
    from pme_sfm.matching.track_features import TRACK_FEATURE_METHODS

    parser.add_argument("scene", type=Path, help="scene folder (cameras.json, poses/)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    parser.add_argument("--num-people", type=int, default=None,
                        help="number of people K (default: estimated from the detections)")
    parser.add_argument("--track-feature", choices=TRACK_FEATURE_METHODS,
                        default=default_conf["track_feature"], help="track feature pooling")
    parser.add_argument("--no-tracking", action="store_true",
                        help="per-frame features, no short-term tracking (= --track-feature none)")
    parser.add_argument("--track-length", type=int, default=default_conf["track_length"],
                        help="frames per short track T")
    parser.add_argument("--cues", choices=CUES, default=default_conf["cues"],
                        help="matching cues; auto = appearance and geometry when available")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def options_from_flags(args) -> dict:
    return {"num_people": args.num_people, "track_feature": "none" if args.no_tracking else args.track_feature,
            "track_length": args.track_length, "cues": args.cues, "overwrite": args.overwrite}


def cli(args) -> int:
    main(args.scene, args.output, command_line_options(args, options_from_flags))
    return 0
