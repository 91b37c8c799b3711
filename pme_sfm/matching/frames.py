"""Per-frame samples and clustering of the stage ``match`` (PME's appearance matching, paper Sec. 3.2): the
detections of one frame over all cameras, their bounds and clustering, the epipolar costs between them, and
the global ids over frames. Pure: no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pme_sfm.scene import Scene


@dataclass
class FrameSamples:
    """The detections of one frame over all cameras, the samples of one clustering.

    keys: [(camera, person index in that camera's PoseFrame)] per sample.
    groups: [N] camera index per sample (the source constraint).
    stored_X: [N x D] features, or None; with ``feature_table``, [N] rows of it.
    tracklets: [N] id of the sample's long single-view track (for linking), -1 = none.
    feature_table: [M x D] one feature per short track (``track_features.track_feature_table``), or None.
    ``X`` is the [N x D] features either way (taken from the table when asked for: a long recording's
    frames share the table instead of holding a copy of each detection's feature).
    """

    frame: int
    keys: list[tuple[str, int]]
    groups: np.ndarray
    stored_X: np.ndarray | None
    tracklets: np.ndarray
    feature_table: np.ndarray | None = None

    @property
    def X(self) -> np.ndarray | None:
        if self.feature_table is None or self.stored_X is None:
            return self.stored_X
        return self.feature_table[self.stored_X]

    def __len__(self) -> int:
        return len(self.keys)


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
    labels, valid = labels.copy(), labels >= 0
    if not valid.any():
        return labels
    span = int(groups.max()) + 1
    pairs = np.unique(labels[valid] * span + groups[valid])  # distinct (cluster, camera)
    cameras = np.bincount(pairs // span, minlength=int(labels.max()) + 1)
    labels[valid & (cameras[np.maximum(labels, 0)] < 2)] = -1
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


def build_tracks(scene: Scene, max_lengths: list[int | None], processes: int = 1) -> list[dict[str, list]]:
    """Each camera's tracks for each of ``max_lengths`` (``tracking.track_camera``): [{camera: tracks}],
    one per length; the (camera, length) pairs in ``processes`` forked processes (each is independent)."""
    from pme_sfm.matching.tracking import track_camera
    from pme_sfm.processes import process_map

    cams = [cam for cam in scene.camera_names if scene.poses.get(cam)]
    jobs = [(cam, length) for length in max_lengths for cam in cams]
    tracks = process_map(lambda job: track_camera(scene.poses[job[0]], job[0],
                                                  image_diagonal_px(scene.cameras[job[0]]), max_length=job[1]),
                         jobs, processes, chunks_per_process=len(jobs))  # one job a chunk
    return [dict(zip(cams, tracks[i * len(cams):(i + 1) * len(cams)])) for i in range(len(max_lengths))]


def tracklet_numbers(tracks: dict[str, list]) -> dict[tuple[str, int, int], int]:
    """{(camera, frame, detection): the number of its tracklet}, numbered over all cameras in order."""
    out: dict[tuple[str, int, int], int] = {}
    for n, tr in enumerate(t for tlist in tracks.values() for t in tlist):
        for f, d in zip(tr.frames, tr.detections):
            out[(tr.camera, f, d)] = n
    return out


def build_frame_samples(scene: Scene, features: dict | tuple[np.ndarray, dict] | None,
                        link_tracks: dict[str, list] | None = None, min_joints: int = 0,
                        min_score: float = 0.0) -> list[FrameSamples]:
    """One FrameSamples per frame (cameras in scene order, people in file order), holding the
    detections with ``min_joints`` joints scoring >= ``min_score`` (the others stay -1).
    features: {(camera, frame): [P x D]}, or (table, {(camera, frame): [P] rows of table}) as
    ``track_features.track_feature_table`` gives them, or None."""
    tracklet_of = tracklet_numbers(link_tracks or {})
    table, per_view = features if isinstance(features, tuple) else (None, features)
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
            if per_view is not None:
                feats.append(per_view[(cam, f)][keep])
        X = np.concatenate(feats) if per_view is not None and feats else None
        trk = np.array([tracklet_of.get((c, f, d), -1) for c, d in keys], dtype=int)
        out.append(FrameSamples(f, keys, np.array(groups, dtype=int), X, trk, table if X is not None else None))
    return out


def cost_keypoints(scene: Scene):
    """Every detection's normalised joints and the joints ``epipolar_pair_cost`` uses
    (``tracklet_ransac.NormalisedKeypoints``: [(camera, frame)] -> (xy [P x 17 x 2], seen [P x 17])),
    computed once for all the geometry rounds: the geometric matching's with its default options."""
    from pme_sfm.matching.geometric import normalised_keypoints

    return normalised_keypoints(scene.cameras, scene.poses)


def epipolar_pair_cost(scene: Scene, samples: FrameSamples, geometries: dict, conf: dict,
                       keypoints=None) -> np.ndarray:
    """[N x N] clipped, scaled epipolar distance between samples of different cameras; NaN = none.

    The distances are ``geometric.epipolar_cost``'s (mean symmetric epipolar distance over the joints
    both see, its default joint score and joints), for every pair of samples whose cameras have a
    geometry at once: one stack of essential matrices, no loop over camera pairs.
    keypoints: ``cost_keypoints(scene)``, or None to normalise this frame's joints here."""
    from pme_sfm.geometry import symmetric_epipolar_px
    from pme_sfm.matching.geometric import default_conf as geometric_conf
    from pme_sfm.matching.tracklet_ransac import focal_px, joint_mask, normalise_keypoints

    n = len(samples)
    cost = np.full((n, n), np.nan)
    position = {c: i for i, c in enumerate(dict.fromkeys(c for c, _ in samples.keys))}  # scene order
    cams = list(position)
    cam_of = np.array([position[c] for c, _ in samples.keys], dtype=int)
    pair_index = np.full((len(cams), len(cams)), -1)
    stack = []
    for (a, b), geo in geometries.items():
        if a in position and b in position:
            pair_index[position[a], position[b]] = len(stack)
            stack.append(geo.E)
    I, J = np.triu_indices(n, 1)
    which = pair_index[cam_of[I], cam_of[J]]
    I, J, which = I[which >= 0], J[which >= 0], which[which >= 0]
    if not len(I):
        return cost
    if keypoints is None:
        joints = joint_mask({"use_face_joints": False})
        xy, seen = zip(*(normalise_keypoints(scene.cameras[c], scene.poses[c][samples.frame].keypoints[[d]],
                                             geometric_conf["min_joint_score"], joints) for c, d in samples.keys))
        xy, seen = np.concatenate(xy), np.concatenate(seen)
    else:
        views = {c: keypoints[(c, samples.frame)] for c in cams}
        xy = np.stack([views[c][0][d] for c, d in samples.keys])
        seen = np.stack([views[c][1][d] for c, d in samples.keys])
    focal = np.array([focal_px(scene.cameras[c]) for c in cams])[cam_of]
    diag = np.array([image_diagonal_px(scene.cameras[c]) for c in cams])[cam_of]
    dist = symmetric_epipolar_px(np.stack(stack)[which], xy[I], xy[J], focal[I, None], focal[J, None])
    both = seen[I] & seen[J]
    mean = np.where(both, dist, 0.0).sum(1) / np.maximum(both.sum(1), 1)
    scale = conf["epipolar_scale_frac"] * 0.5 * (diag[I] + diag[J])
    d = np.where(both.any(1), np.minimum(mean / scale, conf["epipolar_max_cost"]), conf["epipolar_max_cost"])
    cost[I, J] = cost[J, I] = d
    return cost


def partition(labels: np.ndarray) -> tuple:
    """A label-permutation-free signature of a clustering."""
    first = {}
    return tuple(first.setdefault(int(v), len(first)) if v >= 0 else -1 for v in labels)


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


def to_ids(samples: list[FrameSamples], gids: dict[int, np.ndarray], scene: Scene) -> dict:
    ids: dict[tuple[str, int], np.ndarray] = {}
    for s in samples:
        for (cam, d), g in zip(s.keys, gids[s.frame]):
            if (cam, s.frame) not in ids:
                ids[(cam, s.frame)] = np.full(len(scene.poses[cam][s.frame]), -1, dtype=int)
            ids[(cam, s.frame)][d] = g
    return ids
