"""Short-term single-view tracking on hand-built sequences."""
from __future__ import annotations

import numpy as np
import pytest

from pme_sfm.matching.tracking import Tracklet, track_camera
from pme_sfm.scene import PoseFrame

DIAG = 1000.0


def person(cx: float, cy: float, height: float = 200.0) -> np.ndarray:
    """A crude standing person [17 x 3] centred on (cx, cy)."""
    rng = np.random.default_rng(0)  # the same body shape for every call
    offsets = rng.uniform(-0.5, 0.5, size=(17, 2)) * [0.4 * height, height]
    kp = np.ones((17, 3))
    kp[:, :2] = np.array([cx, cy]) + offsets
    return kp


def crossing(num_frames: int = 11, features: bool = False, swap_order: bool = True):
    """Two people walking towards each other along y = 300 and passing with a 60 px y offset.

    Returns the frames and the truth: truth[f][d] = person of detection d in frame f.
    The file order of people flips every frame when ``swap_order`` so that order cannot help.
    """
    frames, truth = {}, {}
    for f in range(num_frames):
        xs = [100 + 60 * f, 700 - 60 * f]
        ys = [300, 360]
        kps = [person(xs[k], ys[k]) for k in range(2)]
        feats = [np.array([1.0, 0.1, 0.0]), np.array([0.1, 1.0, 0.0])]
        order = [1, 0] if swap_order and f % 2 else [0, 1]
        frames[f] = PoseFrame(keypoints=np.stack([kps[k] for k in order]),
                              features=np.stack([feats[k] for k in order]) if features else None)
        truth[f] = order
    return frames, truth


def identities(tracks: list[Tracklet], truth) -> list[set[int]]:
    return [{truth[f][d] for f, d in zip(t.frames, t.detections)} for t in tracks]


def assert_partition(tracks: list[Tracklet], frames: dict[int, PoseFrame]):
    seen = [(f, d) for t in tracks for f, d in zip(t.frames, t.detections)]
    expected = [(f, d) for f, pf in frames.items() for d in range(len(pf))]
    assert sorted(seen) == sorted(expected), "every detection must be in exactly one track"
    for t in tracks:
        assert t.frames == sorted(set(t.frames))
        assert len(t.frames) == len(t.detections)


@pytest.mark.parametrize("features", [False, True])
def test_two_people_crossing_keep_their_tracks(features):
    frames, truth = crossing(features=features)
    tracks = track_camera(frames, "cam0", DIAG, max_length=None)
    assert_partition(tracks, frames)
    assert len(tracks) == 2
    assert all(len(ids) == 1 for ids in identities(tracks, truth))
    assert all(len(t) == len(frames) for t in tracks)


def test_appearance_resolves_people_at_the_same_place():
    # Two people standing on top of each other, then one leaves: only appearance can tell.
    a, b = np.array([1.0, 0.0]), np.array([0.0, 1.0])
    frames = {0: PoseFrame(np.stack([person(300, 300), person(330, 300)]), np.stack([a, b])),
              1: PoseFrame(np.stack([person(315, 300), person(318, 300)]), np.stack([b, a]))}
    tracks = track_camera(frames, "cam0", DIAG, appearance_weight=0.8, geometry_weight=0.2)
    pairs = {(t.detections[0], t.detections[1]) for t in tracks}
    assert pairs == {(0, 1), (1, 0)}


def test_max_length_is_respected_and_tracks_chain():
    frames, truth = crossing(num_frames=25)
    tracks = track_camera(frames, "cam0", DIAG, max_length=10)
    assert_partition(tracks, frames)
    assert max(len(t) for t in tracks) == 10
    assert sorted(len(t) for t in tracks) == [5, 5, 10, 10, 10, 10]
    assert all(len(ids) == 1 for ids in identities(tracks, truth))


def test_gap_is_bridged_only_up_to_max_gap_frames():
    frames = {f: PoseFrame(person(100 + 5 * f, 300)[None]) for f in range(10)}
    frames[4] = PoseFrame(np.zeros((0, 17, 3)))
    del frames[5]  # a frame the camera did not produce at all
    one = track_camera(frames, "cam0", DIAG, max_length=None, max_gap_frames=2)
    assert [t.frames for t in one] == [[0, 1, 2, 3, 6, 7, 8, 9]]
    split = track_camera(frames, "cam0", DIAG, max_length=None, max_gap_frames=1)
    assert [t.frames for t in split] == [[0, 1, 2, 3], [6, 7, 8, 9]]


def test_far_jump_and_new_people_start_new_tracks():
    frames = {0: PoseFrame(person(100, 300)[None]),
              1: PoseFrame(np.stack([person(105, 300), person(800, 300)])),
              2: PoseFrame(person(500, 300)[None])}  # the first person "teleports": refused
    tracks = track_camera(frames, "cam0", DIAG)
    assert_partition(tracks, frames)
    assert [(t.frames, t.detections) for t in tracks] == [([0, 1], [0, 0]), ([1], [1]), ([2], [0])]


def test_deterministic_and_invisible_people_are_singletons():
    frames, _ = crossing()
    frames[3] = PoseFrame(np.concatenate([frames[3].keypoints, np.zeros((1, 17, 3))]))
    runs = [track_camera(frames, "cam0", DIAG) for _ in range(2)]
    assert [(t.frames, t.detections) for t in runs[0]] == [(t.frames, t.detections) for t in runs[1]]
    assert ([3], [2]) in [(t.frames, t.detections) for t in runs[0]]


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="max_length"):
        track_camera({}, "cam0", DIAG, max_length=0)
    with pytest.raises(ValueError, match="image_diag_px"):
        track_camera({}, "cam0", 0.0)
    assert track_camera({}, "cam0", DIAG) == []
