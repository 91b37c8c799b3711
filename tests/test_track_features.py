"""Tracklet features: max of sign voting and its ablation variants (paper Sec. 3.1, Table 4)."""
from __future__ import annotations

import numpy as np
import pytest

from pme_sfm.matching.track_features import (TRACK_FEATURE_METHODS, detection_track_features,
                                             dominant_sign, pool_track_features)
from pme_sfm.matching.tracking import Tracklet
from pme_sfm.scene import PoseFrame

# A track of three frames, four dimensions. Per dimension:
# d0 signs + + -  -> +, max |.| of the positives 0.5 (the flipped -0.9 is discarded)
# d1 signs - + -  -> -, max |.| of the negatives 0.2
# d2 signs + - +  -> +, 0.2
# d3 signs + - 0  -> tie 1:1, sum +0.2 > 0 -> +, 0.3 (zeros do not vote)
TRACK = np.array([[0.5, -0.2, 0.1, 0.3],
                  [0.4, 0.6, -0.3, -0.1],
                  [-0.9, -0.1, 0.2, 0.0]])
EXPECTED = {
    "max_sign_voting": [0.5, -0.2, 0.2, 0.3],
    "mean_sign_voting": [0.45, -0.15, 0.15, 0.3],
    "mean": [0.0, 0.1, 0.0, 0.2 / 3],
    "max": [0.5, 0.6, 0.2, 0.3],
}


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


@pytest.mark.parametrize("method", sorted(EXPECTED))
def test_worked_example(method):
    np.testing.assert_allclose(pool_track_features(TRACK, method=method), unit(EXPECTED[method]),
                               atol=1e-12)


def test_vote_ties_go_to_the_larger_total_magnitude():
    feats = np.array([[[0.2, -0.5, 0.3]], [[-0.4, 0.1, -0.3]]]).transpose(1, 0, 2)  # 1 track, T=2
    np.testing.assert_array_equal(dominant_sign(feats), [[-1, -1, 1]])  # exact zero sum -> +


def test_sign_flip_is_discarded_but_plain_max_is_not():
    # One dimension flips sign in one frame out of five: sign voting ignores the flip.
    rng = np.random.default_rng(0)
    base = unit(rng.normal(size=64))
    frames = np.repeat(base[None], 5, 0) * rng.uniform(0.8, 1.2, size=(5, 64))
    frames[2, :8] *= -3.0
    msv = pool_track_features(frames, method="max_sign_voting")
    np.testing.assert_array_equal(np.sign(msv), np.sign(base))
    assert (np.sign(pool_track_features(frames, method="max")) != np.sign(base)).any()
    assert msv @ base > pool_track_features(frames, method="mean") @ base


def test_batched_with_mask_equals_one_by_one():
    rng = np.random.default_rng(1)
    feats = rng.normal(size=(4, 6, 16))
    mask = np.array([[1] * 6, [1] * 3 + [0] * 3, [1] + [0] * 5, [1, 0, 1, 0, 1, 0]], bool)
    feats[~mask] = 1e3  # padding must not leak into the result
    for method in TRACK_FEATURE_METHODS[:-1]:
        batched = pool_track_features(feats, mask, method)
        for n in range(4):
            np.testing.assert_allclose(batched[n], pool_track_features(feats[n][mask[n]],
                                                                        method=method))
        np.testing.assert_allclose(np.linalg.norm(batched, axis=1), 1.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"method": "median"}, "method"),
    ({"method": "none"}, "method"),
    ({"mask": np.zeros((1, 3), bool)}, "valid frame"),
])
def test_bad_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        pool_track_features(np.ones((1, 3, 4)), **kwargs)


def test_detection_features_take_their_tracks_pooled_feature():
    poses = {"a": {0: PoseFrame(np.zeros((2, 17, 3)), TRACK[:2] * [[1], [2]]),
                   1: PoseFrame(np.zeros((1, 17, 3)), TRACK[1:2] * 5.0),
                   2: PoseFrame(np.zeros((1, 17, 3)), TRACK[2:3])}}
    # Person 1 of frame 0 continues in frames 1, 2; person 0 of frame 0 is alone.
    tracks = [Tracklet("a", [0], [0]), Tracklet("a", [0, 1, 2], [1, 0, 0])]
    out = detection_track_features(poses, tracks, "max_sign_voting")
    np.testing.assert_allclose(out[("a", 0)][0], unit(TRACK[0]))
    pooled = pool_track_features(np.stack([unit(TRACK[1]), unit(TRACK[1]), unit(TRACK[2])]))
    for key, d in ((("a", 0), 1), (("a", 1), 0), (("a", 2), 0)):
        np.testing.assert_allclose(out[key][d], pooled)
    none = detection_track_features(poses, tracks, "none")
    np.testing.assert_allclose(none[("a", 2)][0], unit(TRACK[2]))
    assert poses["a"][1].features[0, 0] == TRACK[1, 0] * 5.0  # inputs untouched
