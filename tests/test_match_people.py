"""Stage `match` on synthetic scenes, its helpers, and its CLI."""
from __future__ import annotations

import collections
import json

import numpy as np
import pytest

from pme_sfm import cli
from pme_sfm.errors import InputError
from pme_sfm.matching import match_people
from pme_sfm.matching.identities import link_identities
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
