"""Cross-view person matching from pose and time alone (no appearance).

For users with keypoints only (e.g. Shelf: OpenPose detections, no images). Three steps:

1. ``estimate_pair_geometries`` (``tracklet_ransac``): per camera pair, one essential matrix found by RANSAC over
   *tracklet pairs*. A hypothesis is a pair of long single-view tracks (camera a, camera b)
   overlapping in time; its joints over the common frames give an essential matrix
   (``cv2.findEssentialMat`` on normalised points, known intrinsics). The hypothesis scores
   the common frames of all the other tracklet pairs whose joints agree with it (symmetric
   epipolar distance in pixels) over most of their common frames; the best one is refined on
   the correspondences of all its agreeing pairs. With labels from an appearance matching,
   the labelled correspondences are used instead of hypotheses (and an earlier round's geometry
   is kept for a pair whose correspondences did not change). Cost (docs/scale.md): the search skips hypotheses its best
   E already explains and stops as RANSAC does; with many cameras only a spanning set of strong
   camera pairs gets a geometry (``pair_graph``).
2. Per frame, the cross-view cost of two detections is the mean symmetric epipolar distance
   of the joints both see, smoothed over a short window along their tracklets (median), and
   detections are grouped across cameras by average-linkage agglomeration under the source
   constraint (one detection per camera per person) with every cross-camera link of a group
   below a threshold (cycle consistency). Groups need >= 2 cameras; singletons stay -1.
3. The per-frame groups vote for links between tracklets; tracklets are clustered into
   people (tracklets of one camera that overlap in time never join); each frame's groups then
   take the person id of their tracklets by Hungarian assignment on those votes, so a person
   keeps one id across the sequence.

Pure: no I/O. Deterministic.
"""
from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import numpy as np
from pme_sfm.geometry import PairGeometry
from pme_sfm.matching.grouping import (assign_ids, cluster_tracklets, cost_normalised, frame_costs,  # noqa: F401
                                       group_frame, group_frames)
from pme_sfm.matching.tracking import Tracklet, track_camera
from pme_sfm.matching.pair_graph import estimate_all
from pme_sfm.matching.tracklet_ransac import (NormalisedKeypoints, TrackletPairGeometry, focal_px,
                                              joint_mask, normalise_keypoints, track_maps)
from pme_sfm.options import BOOL, COUNT, FRACTION, OBJECT, Number, merge_options
from pme_sfm.scene import Camera, PoseFrame

logger = logging.getLogger(__name__)

default_conf = {
    "min_joint_score": 0.2,        # joints with a lower detector score are ignored
    "use_face_joints": False,      # face joints (nose, eyes, ears) are small and badly localised
    "ransac_threshold_px": 4.0,    # findEssentialMat inlier threshold (px, divided by the focal)
    "ransac_iterations": 100,      # RANSAC iterations per hypothesis (the refit uses 1000)
    "agree_threshold_px": 15.0,    # a frame of a tracklet pair agrees with E when its mean
                                   # symmetric epipolar distance (px) is below this ...
    "agree_min_fraction": 0.7,     # ... and the pair agrees when this fraction of its common frames do
    "min_common_frames": None,     # tracklet pairs sharing fewer frames neither hypothesise nor vote;
                                   # None = min(10, max(2, recording frames // 2)) (2 on a 2-frame scene)
    "max_hypotheses": 50,          # single tracklet-pair hypotheses per camera pair (longest first)
    "max_pair_hypotheses": 12,     # ... plus unions of two of the this many longest tracklet pairs
    "hypothesis_confidence": 0.999,  # stop trying hypotheses once one of the best E's agreeing pairs would
                                   # have been among those tried with this probability (as RANSAC)
    "max_fit_points": 400,         # E is fitted on at most this many correspondences, evenly
                                   # spread over the frames (RANSAC time grows with the points)
    "min_agreeing_pairs": 2,       # a camera pair needs this many agreeing tracklet pairs (else no E)
    "refine_iterations": 2,        # re-select agreeing pairs and refit E this many times
    "min_common_joints": 3,        # detections sharing fewer joints get no cross-view cost
    "match_threshold_px": 40.0,    # a group's mean cross-view cost must be below this (px) ...
    "link_threshold_px": 80.0,     # ... and every single cross-camera link of it below this (px)
    "temporal_window": 5,          # cost = median over +- this many frames along both tracklets
    "min_link_votes": None,        # tracklets join one person when grouped together in >= this many
                                   # frames; None = min(3, recording frames)
    "pair_graph_degree": 6,        # camera pairs get a geometry strongest first while one of their cameras
                                   # has fewer than this many, then only to connect the camera graph;
                                   # None = every pair (with <= 7 cameras every pair anyway)
    "tracking": {"max_length": None, "max_gap_frames": 2},  # passed to track_camera
    "threads": 0,                  # camera pairs' geometries estimated in this many threads (0 = CPU
                                   # cores); the same geometries whatever the number
}


@dataclass
class GeometricMatching:
    """What ``match_by_geometry`` returns.

    ids: {(camera, frame): [P] person id per pose entry in file order, -1 = unmatched}.
    geometries: {(cam_a, cam_b): TrackletPairGeometry} for the camera pairs with a geometry.
    tracks: {camera: [Tracklet]} the tracklets used.
    info: diagnostics (counts of groups, people, camera pairs without geometry, ...).
    """

    ids: dict[tuple[str, int], np.ndarray]
    geometries: dict[tuple[str, str], TrackletPairGeometry]
    tracks: dict[str, list[Tracklet]]
    info: dict = field(default_factory=dict)


_PX = Number(0, 10**4, low_open=True)
option_constraints = {
    "min_joint_score": FRACTION,
    "use_face_joints": BOOL,
    "ransac_threshold_px": _PX,
    "ransac_iterations": Number(1, 10**5, integer=True),
    "agree_threshold_px": _PX,
    "agree_min_fraction": FRACTION,
    "min_common_frames": (Number(2, 10**6, integer=True), None),
    "max_hypotheses": Number(1, 10**4, integer=True),
    "max_pair_hypotheses": Number(0, 1000, integer=True),
    "hypothesis_confidence": Number(0, 1, low_open=True, high_open=True),
    "max_fit_points": Number(8, 10**6, integer=True),
    "min_agreeing_pairs": Number(1, 1000, integer=True),
    "refine_iterations": Number(0, 100, integer=True),
    "min_common_joints": Number(1, 17, integer=True),
    "match_threshold_px": _PX,
    "link_threshold_px": _PX,
    "temporal_window": Number(0, 1000, integer=True),
    "min_link_votes": (Number(1, 10**6, integer=True), None),
    "pair_graph_degree": (Number(1, 10**4, integer=True), None),
    "tracking": OBJECT,
    "threads": Number(0, 1024, integer=True),
}
tracking_constraints = {"max_length": (COUNT, None), "max_gap_frames": Number(0, 1000, integer=True)}


def _config(config: dict | None) -> dict:
    """``default_conf`` updated by ``config`` (``tracking`` merged key by key), checked against
    ``option_constraints``; InputError otherwise."""
    config = dict(config or {})
    tracking = merge_options(config.pop("tracking", None), default_conf["tracking"], "geometric matching tracking",
                             tracking_constraints)
    return {**merge_options(config, default_conf, "geometric matching", option_constraints), "tracking": tracking}


def for_recording(conf: dict, poses: dict) -> dict:
    """``conf`` with the options left None ("auto") set from the recording's length: a 2-frame recording
    cannot have tracklet pairs sharing 10 frames nor tracklets grouped together in 3."""
    frames = len({f for per in poses.values() for f in per})
    auto = {"min_common_frames": min(10, max(2, frames // 2)), "min_link_votes": max(1, min(3, frames))}
    return {**conf, **{k: v for k, v in auto.items() if conf[k] is None}}


def _check_poses(cameras: dict[str, Camera], poses: dict) -> dict:
    """The poses in camera order; a camera without intrinsics is an error."""
    unknown = sorted(set(poses) - set(cameras))
    if unknown:
        raise ValueError(f"poses of camera(s) {unknown} but no intrinsics for them "
                         f"(cameras: {sorted(cameras)}).")
    return {cam: poses[cam] for cam in cameras if cam in poses}


def epipolar_cost(camera_a: Camera, kps_a: np.ndarray, camera_b: Camera, kps_b: np.ndarray,
                  geometry: PairGeometry, min_score: float = default_conf["min_joint_score"],
                  min_common_joints: int = 1, use_face_joints: bool = False) -> np.ndarray:
    """Cross-view cost of the people of two cameras at one instant.

    kps_a: [Pa x 17 x 3], kps_b: [Pb x 17 x 3] COCO-17 (x, y, score) in OpenCV pixels.
    geometry: the pair's geometry with E mapping camera a to camera b.
    Returns [Pa x Pb]: the mean symmetric epipolar distance in pixels over the joints both
    see with score > min_score (body joints unless ``use_face_joints``); inf where they share
    fewer than ``min_common_joints``.
    """
    joints = joint_mask({"use_face_joints": use_face_joints})
    xa, sa = normalise_keypoints(camera_a, kps_a, min_score, joints)
    xb, sb = normalise_keypoints(camera_b, kps_b, min_score, joints)
    return cost_normalised(xa, sa, xb, sb, geometry.E, focal_px(camera_a), focal_px(camera_b),
                            min_common_joints)


# ----------------------------------------------------------------------------- pair geometry

def estimate_pair_geometries(cameras: dict[str, Camera], poses: dict[str, dict[int, PoseFrame]],
                             tracks: dict[str, list[Tracklet]] | None = None, config: dict | None = None,
                             labels: dict[tuple[str, int], np.ndarray] | None = None,
                             previous: dict | None = None, normalised: NormalisedKeypoints | None = None
                             ) -> dict[tuple[str, str], TrackletPairGeometry]:
    """One essential matrix per camera pair (cam_a < cam_b in ``cameras`` order).

    poses: {camera: {frame: PoseFrame}}. tracks: {camera: [Tracklet]} (long tracklets; made with
    ``track_camera(max_length=None)`` when None). labels: {(camera, frame): [P] person ids,
    -1 = none} from another matching; when given, the detections sharing an id give the
    correspondences (one "pair" per person and camera pair) instead of tracklet hypotheses.
    Camera pairs without a consistent geometry are left out of the result. previous: the result of
    an earlier call with other labels; pairs whose labelled correspondences did not change keep their
    geometry, the others are estimated afresh. normalised: ``NormalisedKeypoints(cameras, poses, conf)`` of
    an earlier call with the same options (rounds of re-matching need not normalise every joint again).
    """
    poses = _check_poses(cameras, poses)
    conf = for_recording(_config(config), poses)
    if tracks is None and labels is None:
        tracks = _make_tracklets(cameras, poses, conf)
    norm = normalised if normalised is not None else NormalisedKeypoints(cameras, poses, conf)
    return estimate_all(cameras, poses, tracks, conf, norm, labels, previous)


def normalised_keypoints(cameras: dict[str, Camera], poses: dict[str, dict[int, PoseFrame]],
                         config: dict | None = None) -> NormalisedKeypoints:
    """The ``normalised`` argument of ``estimate_pair_geometries`` for these poses and options."""
    return NormalisedKeypoints(cameras, _check_poses(cameras, poses), _config(config))


def make_tracklets(cameras: dict[str, Camera], poses: dict[str, dict[int, PoseFrame]],
                config: dict | None = None) -> dict[str, list[Tracklet]]:
    """Long single-view tracklets per camera (``config["tracking"]`` is passed to track_camera)."""
    return _make_tracklets(cameras, poses, _config(config))


def _make_tracklets(cameras, poses, conf) -> dict[str, list[Tracklet]]:
    return {cam: track_camera(poses[cam], cam, float(np.hypot(cameras[cam].width, cameras[cam].height)),
                              **conf["tracking"])
            for cam in cameras if cam in poses}


# ----------------------------------------------------------------------------- matching

def match_by_geometry(cameras: dict[str, Camera], poses: dict[str, dict[int, PoseFrame]],
                      tracks: dict[str, list[Tracklet]] | None = None,
                      config: dict | None = None) -> GeometricMatching:
    """Match people across cameras from keypoints and time alone.

    cameras: {name: Camera} (intrinsics only); poses: {camera: {frame: PoseFrame}};
    tracks: long tracklets per camera (made with ``config["tracking"]`` when None);
    config: overrides of ``default_conf`` (unknown keys raise ValueError).
    Returns a ``GeometricMatching``: ``.ids[(camera, frame)]`` holds one person id per pose
    entry in file order (-1 = unmatched; ids are consistent over the sequence),
    ``.geometries`` the camera-pair geometries, ``.tracks`` the tracklets, ``.info`` counts.
    """
    poses = _check_poses(cameras, poses)
    conf = for_recording(_config(config), poses)
    if tracks is None:
        tracks = _make_tracklets(cameras, poses, conf)
    owner, per_track = track_maps(tracks)
    for cam, frames in poses.items():
        for f, pf in frames.items():
            for d in range(len(pf)):
                if (cam, f, d) not in owner:
                    raise ValueError(f"detection {d} of camera {cam!r} frame {f} is in no track; "
                                     "tracks must cover every detection (see track_camera).")
    norm = NormalisedKeypoints(cameras, poses, conf)
    geometries = estimate_all(cameras, poses, tracks, conf, norm)
    raw = frame_costs(cameras, poses, geometries, norm, conf)
    groups_by_frame, votes = group_frames(poses, geometries, raw, owner, conf)
    person_of = cluster_tracklets(votes, per_track, conf["min_link_votes"])
    ids, num_groups, num_fresh = assign_ids(poses, groups_by_frame, person_of, owner)
    info = {
        "num_camera_pairs": len(list(itertools.combinations(poses, 2))),
        "num_camera_pairs_with_geometry": len(geometries),
        "num_tracks": sum(len(t) for t in tracks.values()),
        "num_groups": num_groups,
        "num_groups_without_track_person": num_fresh,
        "num_people": len({v for arr in ids.values() for v in arr if v >= 0}),
        "num_matched_detections": int(sum((v >= 0).sum() for v in ids.values())),
        "num_detections": int(sum(len(v) for v in ids.values())),
    }
    logger.info("geometric matching: %s", info)
    return GeometricMatching(ids=ids, geometries=geometries, tracks=tracks, info=info)
