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
from collections import defaultdict
from pathlib import Path

import numpy as np

from pme_sfm.atomic import staged_outputs, write_json
from pme_sfm.errors import InputError
from pme_sfm.matching.track_features import TRACK_FEATURE_METHODS
from pme_sfm.options import BOOL, FRACTION, OBJECT, POSITIVE, Number, OneOf, command_line_options, merge_options
from pme_sfm.processes import num_processes, process_map
from pme_sfm.matching.frames import (FrameSamples, build_frame_samples, build_tracks, cluster_frame,  # noqa: F401
                                     drop_short_lived_ids, epipolar_pair_cost, estimate_num_people,
                                     frame_cluster_bounds, partition, to_ids, tracklet_numbers)
from pme_sfm.matching.pair_support import cap_people_per_view, unmatch_unsupported_cameras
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
    "geometry_recluster_tol": 0.05,  # from round 2 on, a frame whose epipolar costs moved by at most this
                                 # (units of epipolar_scale_frac) keeps its labels instead of re-clustering
    "epipolar_scale_frac": 0.02,  # epipolar distance (fraction of image diagonal) costing 1 unit
    "epipolar_max_cost": 2.0,    # clip of the epipolar cost (outliers should not dominate)
    "geometry_weight": 0.25,     # weight of the epipolar cost against 1/2 squared feature distance
    "n_init": 4,                 # k-means restarts per frame
    "random_state": 0,           # seed of the k-means++ seeding
    "link_min_votes": 2,         # frames two tracklets must share a cluster in to be one person
    "identity_join_tracklets": None,  # ids held by this many tracklets and never seen together are
                                 # joined as one person (identities.join_split_identities); None = never
                                 # (1 fixed 9 -> 3 ids at 3000 frames but joined onto ids the linking had
                                 # mixed at 30,000 frames: docs/scale.md)
    "identity_merge_similarity": None,  # ids whose mean re-ID features are this similar (cosine) and that
                                 # share (almost) no view are joined as one person seen apart in time;
                                 # None = never (0.9 joined two people at 30,000 frames: docs/scale.md)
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
    "processes": 0,              # reading the pose files, tracking (per camera) and clustering (per frame) in
                                 # this many forked processes (0 = CPU cores, 1 = in this process); the same
                                 # ids either way
    "overwrite": False,          # replace existing outputs
}
option_constraints = {
    "num_people": (Number(1, 1000, integer=True), None),
    "num_people_quantile": Number(0, 1, low_open=True),
    "track_feature": OneOf(tuple(TRACK_FEATURE_METHODS)),
    "track_length": Number(1, 10**4, integer=True),
    "cues": OneOf(CUES),
    "geometry_iterations": Number(0, 100, integer=True),
    "geometry_recluster_tol": Number(0, 100),
    "epipolar_scale_frac": Number(0, 1, low_open=True),
    "epipolar_max_cost": POSITIVE,
    "geometry_weight": Number(0, 100),
    "n_init": Number(1, 1000, integer=True),
    "random_state": Number(0, 2**31 - 1, integer=True),
    "link_min_votes": Number(1, 10**6, integer=True),
    "identity_join_tracklets": (Number(1, 10**6, integer=True), None),
    "identity_merge_similarity": (Number(-1, 1), None),
    "min_confident_joints": Number(0, 17, integer=True),
    "min_joint_score": FRACTION,
    "min_identity_frames": Number(0, 10**6, integer=True),
    "max_people_per_view": Number(1, 1000, integer=True),
    "min_pair_inlier_ratio": FRACTION,
    "geometric": OBJECT,
    "processes": Number(0, 1024, integer=True),
    "overwrite": BOOL,
}


# frames of a recording below which its tracking and clustering stay in one process: about 1-3 ms of work
# per frame, against about 0.2 s to fork the workers and end them
MIN_FRAMES_FOR_PROCESSES = 1000


# ----------------------------------------------------------------------------- helpers (no I/O)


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


# ----------------------------------------------------------------------------- stage

def merge_conf(config: dict | None) -> dict:
    from pme_sfm.matching import geometric

    conf = merge_options(config, default_conf, "match", option_constraints)
    geometric._config(conf["geometric"])  # its options checked now, not after the appearance rounds
    return conf


def match_scene(scene: Scene, conf: dict, progress: bool = True, release_features: bool = False
                ) -> tuple[dict, dict]:
    """Match the people of a loaded scene. Returns ({(camera, frame): ids [P]}, report).

    Views with more than ``max_people_per_view`` detections are matched on their most confident
    ones; the others stay -1 (a warning says how many). ``release_features``: the scene's re-ID
    features are dropped from it once pooled into the track features (a caller that needs them no
    more: 256 floats per detection are most of a long recording's memory)."""
    from threadpoolctl import threadpool_limits

    t_start = time.perf_counter()
    capped, kept = cap_people_per_view(scene, int(conf["max_people_per_view"]), float(conf["min_joint_score"]))
    # one BLAS thread: matching is many small matrix problems, which OpenBLAS threads slow down
    # (an SVD of 2000 x 6: 0.5 ms on one thread, 3-40 ms on two shared cores)
    with threadpool_limits(1, user_api="blas"):
        ids, report = _match_scene(capped, conf, progress, release_features)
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


def _match_scene(scene: Scene, conf: dict, progress: bool = True, release_features: bool = False
                 ) -> tuple[dict, dict]:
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
    timing: dict = {}
    if "appearance" not in cues:
        t0 = time.perf_counter()
        # The geometric matcher makes its own long tracklets (its tracking options).
        result = geometric.match_by_geometry(scene.cameras, scene.poses, config=conf["geometric"])
        ids = {key: np.asarray(v, dtype=int) for key, v in result.ids.items()}
        if conf["identity_join_tracklets"] is not None:
            ids, report["identities_joined"] = _join_split_identities(ids, result.tracks,
                                                                      int(conf["identity_join_tracklets"]))
        report["tracking"] = {"enabled": True, "track_length": None, "track_feature": "none",
                              "num_short_tracks": 0, "num_link_tracks": result.info["num_tracks"]}
        report["num_pair_geometries"] = len(result.geometries)
        report["geometry_info"] = result.info
        timing["geometry_matching_s"] = time.perf_counter() - t0
    else:
        ids, features = _match_by_appearance(scene, conf, k, cues, report, timing, progress, release_features)
    ids, report["short_lived_ids_dropped"] = drop_short_lived_ids(
        ids, min(int(conf["min_identity_frames"]), len(scene.frames)))
    if "appearance" in cues and conf["identity_merge_similarity"] is not None:
        from pme_sfm.matching.identities import merge_split_identities

        ids, report["identities_merged"] = merge_split_identities(ids, *features,
                                                                  float(conf["identity_merge_similarity"]))
        ids, _ = drop_short_lived_ids(ids, 0)  # numbered 0, 1, ... by first appearance again
    # Every (camera, frame) of the scene gets a line, also frames with nobody.
    for cam, frames in scene.poses.items():
        for f, pf in frames.items():
            ids.setdefault((cam, f), np.full(len(pf), -1, dtype=int))
    report["timing"] = timing
    return ids, report


def _match_by_appearance(scene: Scene, conf: dict, k: int, cues: list[str], report: dict, timing: dict,
                         progress: bool, release_features: bool = False) -> tuple[dict, tuple]:
    """PME's matching: track features, per-frame clustering, ids over time; then the geometry rounds.
    Returns (ids, the track features: ``track_feature_table``'s (table, rows))."""
    from pme_sfm.matching.identities import link_identities
    from pme_sfm.matching.track_features import track_feature_table

    method = conf["track_feature"]
    track_length = int(conf["track_length"])
    tracking = method != "none" and track_length > 1
    processes = num_processes(conf["processes"])
    t0 = time.perf_counter()
    link_tracks, *short_tracks = build_tracks(scene, [None, track_length] if tracking else [None],
                                              processes if len(scene.frames) >= MIN_FRAMES_FOR_PROCESSES else 1)
    short_tracks = short_tracks[0] if tracking else {}
    report["tracking"] = {"enabled": tracking, "track_length": track_length if tracking else 1,
                          "track_feature": method if tracking else "none",
                          "num_short_tracks": sum(map(len, short_tracks.values())),
                          "num_link_tracks": sum(map(len, link_tracks.values()))}
    timing["tracking_s"] = time.perf_counter() - t0
    features = track_feature_table(
        scene.poses, [t for ts in short_tracks.values() for t in ts], method if tracking else "none")
    if release_features:  # nothing after the pooling reads them
        for frames in scene.poses.values():
            for f, pf in frames.items():
                frames[f] = PoseFrame(pf.keypoints)
    samples = [s for s in build_frame_samples(scene, features, link_tracks, int(conf["min_confident_joints"]),
                                              float(conf["min_joint_score"])) if len(s)]
    t0 = time.perf_counter()

    def timed_cluster(s: FrameSamples) -> tuple[np.ndarray, float]:
        t1 = time.perf_counter()
        return cluster_frame(s, k, conf), 1e3 * (time.perf_counter() - t1)

    clustered = process_map(timed_cluster, samples, processes, min_items=MIN_FRAMES_FOR_PROCESSES,
                            progress=progress, desc="matching frames", unit="frame")
    labels = {s.frame: frame_labels for s, (frame_labels, _) in zip(samples, clustered)}
    per_frame_ms = [ms for _, ms in clustered]
    timing["clustering_s"] = time.perf_counter() - t0
    timing["clustering_ms_per_frame_median"] = float(np.median(per_frame_ms)) if per_frame_ms else 0.0
    gids = link_identities(labels, {s.frame: s.tracklets for s in samples},
                           {s.frame: s.groups for s in samples}, int(conf["link_min_votes"]))
    ids = to_ids(samples, gids, scene)
    if "geometry" in cues:
        t0 = time.perf_counter()
        ids = _geometry_rounds(scene, conf, k, samples, labels, ids, link_tracks, report, progress, processes)
        timing["geometry_s"] = time.perf_counter() - t0
    if conf["identity_join_tracklets"] is not None:
        ids, report["identities_joined"] = _join_split_identities(ids, link_tracks,
                                                                  int(conf["identity_join_tracklets"]))
    return ids, features


def _join_split_identities(ids: dict, tracks: dict, min_tracklets: int) -> tuple[dict, int]:
    """``identities.join_split_identities`` on the final ids, with the long tracklets ``tracks``
    ({camera: [Tracklet]}) as the evidence -> (ids, number of ids joined away)."""
    from pme_sfm.matching.identities import join_split_identities

    owner = tracklet_numbers(tracks)
    cam_index = {cam: i for i, cam in enumerate(sorted({c for c, _ in ids}))}
    per_frame: dict[int, list] = defaultdict(list)
    for (cam, f), v in sorted(ids.items()):
        per_frame[f].extend((cam, d, int(g), owner.get((cam, f, d), -1)) for d, g in enumerate(v))
    gids = {f: np.array([g for *_, g, _ in rows], dtype=int) for f, rows in per_frame.items()}
    joined = join_split_identities(gids, {f: np.array([t for *_, t in rows], dtype=int) for f, rows in per_frame.items()},
                                   {f: np.array([cam_index[c] for c, *_ in rows]) for f, rows in per_frame.items()},
                                   min_tracklets)
    if joined is gids:
        return ids, 0
    out = {key: v.copy() for key, v in ids.items()}
    for f, rows in per_frame.items():
        for (cam, d, _, _), g in zip(rows, joined[f]):
            out[(cam, f)][d] = g
    before = len({int(g) for v in gids.values() for g in v if g >= 0})
    return out, before - len({int(g) for v in joined.values() for g in v if g >= 0})


def _geometry_rounds(scene, conf, k, samples, labels, ids, link_tracks, report, progress, processes=1) -> dict:
    """Re-match with the epipolar costs of the pair geometries of the current matches, until stable.

    From the second round on, a frame whose epipolar costs moved by at most ``geometry_recluster_tol``
    since it was last clustered keeps its labels (0: only frames with the very same costs, which the
    clustering would give the same labels again)."""
    from pme_sfm.matching import geometric
    from pme_sfm.matching.frames import cost_keypoints
    from pme_sfm.matching.identities import link_identities

    # every detection's normalised joints, once for all rounds (one copy when the options agree)
    normalised = geometric.normalised_keypoints(scene.cameras, scene.poses, conf["geometric"])
    same_joints = all(geometric._config(conf["geometric"])[key] == geometric.default_conf[key]
                      for key in ("min_joint_score", "use_face_joints"))
    keypoints = normalised if same_joints else cost_keypoints(scene)
    tol = float(conf["geometry_recluster_tol"])
    rounds, geometries, used_cost = 0, None, {}
    reclustered = []
    for rounds in range(1, int(conf["geometry_iterations"]) + 1):
        # a pair whose matches did not change keeps the previous round's geometry
        geometries = geometric.estimate_pair_geometries(scene.cameras, scene.poses, link_tracks,
                                                        config=conf["geometric"], labels=ids, previous=geometries,
                                                        normalised=normalised)

        def recluster(s: FrameSamples) -> tuple[np.ndarray, np.ndarray] | None:
            """(costs, labels) of the frame clustered with this round's costs; None = it keeps its labels."""
            pc = epipolar_pair_cost(scene, s, geometries, conf, keypoints)
            before = used_cost.get(s.frame)
            if before is not None and _same_costs(pc, before, tol):
                return None
            return pc, cluster_frame(s, k, conf, pair_cost=pc)

        changed = clustered = 0
        new_labels = {}
        for s, result in zip(samples, process_map(recluster, samples, processes, min_items=MIN_FRAMES_FOR_PROCESSES,
                                                  progress=progress, desc=f"re-matching with geometry ({rounds})",
                                                  unit="frame")):
            if result is None:
                new_labels[s.frame] = labels[s.frame]
                continue
            used_cost[s.frame], new_labels[s.frame] = result
            clustered += 1
            changed += partition(new_labels[s.frame]) != partition(labels[s.frame])
        labels = new_labels
        reclustered.append(clustered)
        gids = link_identities(labels, {s.frame: s.tracklets for s in samples},
                               {s.frame: s.groups for s in samples}, int(conf["link_min_votes"]))
        ids = to_ids(samples, gids, scene)
        logger.info("geometry round %d: %d pair geometries, %d frames re-clustered, %d changed", rounds,
                    len(geometries), clustered, changed)
        if changed == 0:
            break
    report["geometry_rounds"] = rounds
    report["geometry_frames_reclustered"] = reclustered
    report["num_pair_geometries"] = len(geometries or {})
    return ids


def _same_costs(cost: np.ndarray, before: np.ndarray, tol: float) -> bool:
    """The pair costs of a frame within ``tol`` of those it was clustered with (the same pairs have one)."""
    if cost.shape != before.shape:
        return False
    known = ~np.isnan(cost)
    if not np.array_equal(known, ~np.isnan(before)):
        return False
    return bool(np.all(np.abs(cost[known] - before[known]) <= tol))


def main(scene_dir: str | Path, out_dir: str | Path, config: dict | None = None, scene: Scene | None = None,
         release_features: bool = False) -> Path:
    """Match the people of SCENE; writes OUT/identities.jsonl and OUT/matching.json.
    ``scene``: SCENE already read by ``load_scene`` (the pipeline reads it once for every stage);
    ``release_features``: its re-ID features may be dropped from it once pooled (the caller's later
    stages do not read them). A scene read here is always released so."""
    conf = merge_conf(config)
    out_dir = Path(out_dir)
    out = out_dir / "identities.jsonl"
    release_features = release_features or scene is None
    scene = scene if scene is not None else load_scene(scene_dir, processes=num_processes(conf["processes"]))
    with staged_outputs(out_dir, overwrite=conf["overwrite"], last=("identities.jsonl",),
                        inputs=[scene_dir], expected=["identities.jsonl", "matching.json"]) as tmp:
        ids, report = match_scene(scene, conf, release_features=release_features)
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
