"""Stage `match` on synthetic scenes, its helpers, and its CLI."""
from __future__ import annotations

import collections
import json

import numpy as np
import pytest

from pme_sfm import cli
from pme_sfm.errors import InputError
from pme_sfm.matching import match_people
from pme_sfm.matching.identities import join_split_identities, link_identities
from pme_sfm.evaluation.metrics import clustering_scores, pooled_clustering_scores
from pme_sfm.scene import read_gt, read_identities


def scores(scene, identities_path):
    """(per-frame pooled scores, scores of all frames together = id consistency over time)."""
    pred, truth = read_identities(identities_path), read_gt(scene).identities
    assert set(pred) == set(truth)
    per_frame = collections.defaultdict(lambda: ([], []))
    for (cam, f), t in truth.items():
        assert len(pred[(cam, f)]) == len(t)
        per_frame[f][0].extend(pred[(cam, f)])
        per_frame[f][1].extend(t)
    frames = [(np.array(p), np.array(t)) for p, t in per_frame.values()]
    whole = clustering_scores(np.concatenate([p for p, _ in frames]),
                              np.concatenate([t for _, t in frames]))
    return pooled_clustering_scores(frames), whole


@pytest.fixture(scope="module")
def scene(synth_scene):
    return synth_scene("default", num_frames=40)


def test_stage_matches_people_consistently_over_time(scene, tmp_path):
    out = match_people.main(scene, tmp_path / "out", {"num_people": 3})
    per_frame, whole = scores(scene, out)
    assert per_frame["adjusted_rand_index"] >= 0.9
    assert whole["adjusted_rand_index"] >= 0.85  # one id per person across frames
    report = json.loads((tmp_path / "out" / "matching.json").read_text())
    assert report["cues"] == ["appearance", "geometry"]
    assert report["num_people"] == 3 and "given" in report["num_people_source"]["method"]
    # every pose entry got an id, unmatched ones -1, and no camera uses one id twice in a frame
    for ids in read_identities(out).values():
        kept = ids[ids >= 0]
        assert len(kept) == len(np.unique(kept))


def test_no_tracking_and_appearance_only(scene, tmp_path):
    out = match_people.main(scene, tmp_path, {"cues": "appearance", "track_feature": "none"})
    report = json.loads((tmp_path / "matching.json").read_text())
    assert report["cues"] == ["appearance"] and report["tracking"]["enabled"] is False
    assert report["num_people"] == 3 and "estimated" in report["num_people_source"]["method"]
    assert scores(scene, out)[0]["adjusted_rand_index"] >= 0.7


@pytest.mark.slow
def test_geometry_only_when_the_scene_has_no_features(synth_scene, tmp_path):
    scene = synth_scene("default", num_frames=40, features=False)
    out = match_people.main(scene, tmp_path, {})
    assert json.loads((tmp_path / "matching.json").read_text())["cues"] == ["geometry"]
    assert scores(scene, out)[0]["adjusted_rand_index"] >= 0.8
    with pytest.raises(InputError, match="no 'feature'"):
        match_people.main(scene, tmp_path / "x", {"cues": "appearance"})


def test_bad_options_raise_input_error(scene, tmp_path):
    for conf, match in (({"colour": 1}, "match: unknown option"),
                        ({"track_feature": "median"}, "track_feature"),
                        ({"num_people": 0}, "num_people"),
                        ({"cues": "sound"}, "cues")):
        with pytest.raises(InputError, match=match):
            match_people.main(scene, tmp_path / "bad", conf)


@pytest.mark.parametrize("groups, k, expected", [
    ([0, 0, 0, 1], 3, (3, 1, 2)),        # 4 samples cannot give 3 clusters of 2
    ([0, 1, 2, 0, 1, 2], 1, (2, 2, 3)),  # a camera sees two people: at least two clusters
    ([0, 1], 5, (1, 2, 2)),              # more people than detections
    ([0, 0], 2, (2, 1, 1)),              # one camera
])
def test_frame_bounds_are_always_feasible(groups, k, expected):
    assert match_people.frame_cluster_bounds(len(groups), np.array(groups), k) == expected


def test_cluster_frame_degenerate_frames():
    def frame(groups, dim=4):
        rng = np.random.default_rng(0)
        return match_people.FrameSamples(0, [("c", i) for i in range(len(groups))],
                                         np.array(groups), rng.normal(size=(len(groups), dim)),
                                         np.full(len(groups), -1))
    conf = match_people.default_conf
    assert match_people.cluster_frame(frame([]), 3, conf).shape == (0,)
    np.testing.assert_array_equal(match_people.cluster_frame(frame([0, 0, 0]), 3, conf), -1)
    labels = match_people.cluster_frame(frame([0, 1, 1, 0, 2]), 6, conf)
    assert (labels >= 0).sum() >= 2  # clusters seen by one camera only are -1, others kept


def test_link_identities_follows_tracklets_across_relabelled_frames():
    # Two people, two cameras, per-frame labels permuted each frame; tracklets 0..3.
    labels = {0: np.array([0, 1, 0, 1]), 1: np.array([1, 0, 1, 0]), 2: np.array([0, 1, 1, 0])}
    tracklets = {0: np.array([0, 1, 2, 3]), 1: np.array([0, 1, 2, 3]), 2: np.array([0, 1, 3, 2])}
    groups = {f: np.array([0, 0, 1, 1]) for f in labels}
    ids = link_identities(labels, tracklets, groups)
    for f in labels:
        np.testing.assert_array_equal(ids[f], [0, 1, 0, 1] if f < 2 else [0, 1, 1, 0])


def _frames(rows):
    """[(ids, tracklets, cameras) per frame] -> the three {frame: array} dicts."""
    return ({f: np.array(r[i]) for f, r in enumerate(rows)} for i in range(3))


def test_split_ids_that_take_turns_on_one_tracklet_are_joined():
    # One person in cameras 0 and 1 (tracklets 10, 11) gets id 0 or 2 by turns, and in frame 4 the two
    # cameras' detections of them fell into two clusters (ids 2 and 0); person 1 (tracklets 20, 21) is id 1.
    rows = [([0, 0, 1, 1], [10, 11, 20, 21], [0, 1, 0, 1]),
            ([2, 2, 1, 1], [10, 11, 20, 21], [0, 1, 0, 1]),
            ([0, 0, 1, 1], [10, 11, 20, 21], [0, 1, 0, 1]),
            ([2, 2, 1, 1], [10, 11, 20, 21], [0, 1, 0, 1]),
            ([2, 0, 1, 1], [10, 11, 20, 21], [0, 1, 0, 1])]
    gids, tracklets, cams = _frames(rows)
    out = join_split_identities(gids, tracklets, cams)
    assert all(list(out[f]) == [0, 0, 1, 1] for f in out)
    # with no frame allowed in common the split frame keeps them apart; too few tracklets: nothing joined
    assert [list(v) for v in join_split_identities(gids, tracklets, cams, min_shared_allowed=0).values()] == \
        [[0, 0, 1, 1], [2, 2, 1, 1], [0, 0, 1, 1], [2, 2, 1, 1], [2, 0, 1, 1]]
    assert join_split_identities(gids, tracklets, cams, min_tracklets=3) is gids


def test_ids_seen_together_are_never_joined_even_through_a_chain():
    # Ids 0 and 1 are two people seen together (frames 0-3); id 2 follows both of them on tracklets
    # (a tracker's id switch in camera 0: tracklet 10 holds ids 0 and 2, tracklet 11 ids 1 and 2).
    rows = [([0, 1], [10, 11], [0, 1])] * 4 + [([2, -1], [10, 11], [0, 1]), ([-1, 2], [10, 11], [0, 1])]
    gids, tracklets, cams = _frames(rows)
    out = join_split_identities(gids, tracklets, cams)
    joined = {int(out[4][0]), int(out[5][1])}
    assert out[0][0] != out[0][1]  # the two people stay apart
    assert len(joined) == 1 and joined <= {int(out[0][0]), int(out[0][1])}  # id 2 joins one of them only


def test_a_camera_holding_a_joined_id_twice_loses_both_detections():
    # Ids 0 and 1 take turns on tracklet 10 (camera 0); in frame 2 camera 1 holds both: its two detections
    # are one person twice, which of them is right is unknown.
    rows = [([0, -1], [10, 20], [0, 1]), ([1, -1], [10, 20], [0, 1]), ([0, 1, 1], [10, 20, 21], [0, 1, 1])]
    gids, tracklets, cams = _frames(rows)
    out = join_split_identities(gids, tracklets, cams)
    assert list(out[0]) == [0, -1] and list(out[1]) == [0, -1] and list(out[2]) == [0, -1, -1]


@pytest.mark.slow
def test_joining_split_ids_keeps_one_pure_id_per_person(synth_scene, tmp_path):
    """300 frames: with the join, three ids that each hold one person over the whole recording, and
    per-frame scores no lower than without it (it also rejoins a frame's person split into two clusters)."""
    root = synth_scene("default", num_frames=300)
    with_join = scores(root, match_people.main(root, tmp_path / "join", {"identity_join_tracklets": 1}))
    without = scores(root, match_people.main(root, tmp_path / "off", {}))
    assert with_join[0]["f_score"] >= without[0]["f_score"] and with_join[0]["f_score"] > 0.99
    assert with_join[1]["adjusted_rand_index"] > 0.99  # the whole recording at once: one id per person
    ids = {int(i) for v in read_identities(tmp_path / "join" / "identities.jsonl").values() for i in v if i >= 0}
    assert ids == {0, 1, 2}


def test_cli_runs_and_refuses_existing_outputs(scene, tmp_path, caplog):
    out = tmp_path / "cli"
    argv = ["match", str(scene), "-o", str(out), "--num-people", "3", "--no-tracking",
            "--cues", "appearance"]
    assert cli.main(argv) == 0
    first = (out / "identities.jsonl").stat().st_mtime_ns
    assert cli.main(argv) == 2  # refused before any work: the outputs exist and --overwrite is not given
    assert "--overwrite" in caplog.text
    assert (out / "identities.jsonl").stat().st_mtime_ns == first
    assert cli.main(argv + ["--overwrite", "--track-length", "5"]) == 0
    assert json.loads((out / "matching.json").read_text())["tracking"]["enabled"] is False
    assert cli.main(["match", str(tmp_path / "nowhere"), "-o", str(out), "--overwrite"]) == 2


def test_short_lived_ids_are_dropped_and_renumbered():
    import numpy as np

    from pme_sfm.matching.match_people import drop_short_lived_ids

    ids = {("a", f): np.array([7, 9 if f == 2 else -1]) for f in range(5)}
    ids[("b", 3)] = np.array([4, 7])
    out, dropped = drop_short_lived_ids(ids, 3)
    assert dropped == 2  # id 9 (one frame) and id 4 (one frame)
    assert all(v[0] == 0 for k, v in out.items() if k[0] == "a")
    assert out[("a", 2)][1] == -1 and list(out[("b", 3)]) == [-1, 0]
