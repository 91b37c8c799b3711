"""Work on both cores (``processes.process_map``): the forked workers give what one process gives, in order,
for the map itself, the reading of the pose files, the matching (tracking, clustering, geometry rounds) and
the triangulation of every frame; a worker's error or death is raised in the parent."""
from __future__ import annotations

import os
import shutil
import time

import numpy as np
import pytest

from pme_sfm import processes
from pme_sfm.errors import InputError, StageError
from pme_sfm.matching import match_people
from pme_sfm.reconstruction import reconstruct, skeletons
from pme_sfm.scene import load_scene, read_gt, read_identities

NUM_FRAMES = 40


@pytest.fixture(scope="module")
def scene_dir(synth_scene):
    return synth_scene("default", num_frames=NUM_FRAMES)


@pytest.fixture
def pools(monkeypatch):
    """The worker pools process_map starts, counted; the thresholds below which work stays in one process
    lowered to this test scene's size (so that its work does go to the workers)."""
    from concurrent.futures import ProcessPoolExecutor

    from pme_sfm.scene import folder

    started = []

    class CountedPool(ProcessPoolExecutor):
        def __init__(self, *args, **kwargs):
            started.append(args[0] if args else kwargs.get("max_workers"))
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(processes, "ProcessPoolExecutor", CountedPool)
    monkeypatch.setattr(match_people, "MIN_FRAMES_FOR_PROCESSES", 10)
    monkeypatch.setattr(folder, "_MIN_CHUNKS_FOR_PROCESSES", 2)
    monkeypatch.setattr(folder, "_FILES_PER_CHUNK", 7)
    return started


def _fails_at(x: int) -> int:
    if x == 37:
        raise ValueError(f"item {x} is bad")
    return x


def test_short_work_stays_in_this_process():
    assert {pid for pid in processes.process_map(lambda x: os.getpid(), range(50), 2, min_items=51)} == {os.getpid()}
    assert os.getpid() not in processes.process_map(lambda x: os.getpid(), range(50), 2, min_items=50)


def test_process_map_is_the_ordered_map_and_runs_in_children():
    items = list(range(101))
    assert processes.process_map(lambda x: (x * x, os.getpid()), items, 1) == [(x * x, os.getpid()) for x in items]
    out = processes.process_map(lambda x: (x * x, os.getpid()), items, 2, chunks_per_process=3)
    assert [v for v, _ in out] == [x * x for x in items]
    pids = {pid for _, pid in out}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2  # a fast worker may take every chunk


@pytest.mark.parametrize("n, chunks", [(0, 4), (1, 4), (7, 3), (10, 10), (5, 9)])
def test_chunk_bounds_cover_every_item_once_in_order(n, chunks):
    bounds = processes.chunk_bounds(n, chunks)
    assert [i for a, b in bounds for i in range(a, b)] == list(range(n))
    assert all(b > a for a, b in bounds) or n == 0
    sizes = [b - a for a, b in bounds]
    assert max(sizes, default=0) - min(sizes, default=0) <= 1


def test_an_error_in_a_worker_is_raised_in_the_parent():
    with pytest.raises(ValueError, match="item 37 is bad"):
        processes.process_map(_fails_at, range(100), 2)
    assert processes._WORK is None  # nothing of the failed map is kept


def test_a_worker_that_dies_is_a_stage_error_not_a_hang():
    with pytest.raises(StageError, match="worker process died"):
        processes.process_map(lambda x: os._exit(3) if x == 5 else x, range(20), 2)


def test_a_scene_read_in_two_processes_is_the_scene_read_in_one(scene_dir, pools):
    one = load_scene(scene_dir, processes=1)
    assert pools == []
    two = load_scene(scene_dir, processes=2)
    assert pools == [2]
    assert list(one.poses) == list(two.poses)
    for cam, frames in one.poses.items():
        assert list(frames) == list(two.poses[cam])
        for f, pf in frames.items():
            np.testing.assert_array_equal(pf.keypoints, two.poses[cam][f].keypoints)
            np.testing.assert_array_equal(pf.features, two.poses[cam][f].features)
    lean = load_scene(scene_dir, features=False, processes=2)
    assert not lean.has_features and one.has_features


@pytest.mark.parametrize("fault", ["malformed", "duplicate_frame"])
def test_the_first_bad_file_is_named_whatever_the_processes(scene_dir, tmp_path, fault, pools):
    bad = tmp_path / "scene"
    shutil.copytree(scene_dir, bad)
    cam_dir = sorted((bad / "poses").iterdir())[1]
    files = sorted(cam_dir.glob("*.json"))
    if fault == "malformed":
        files[25].write_text('{"people": [')
        (sorted((bad / "poses").iterdir())[3] / files[2].name).write_text("[1, 2")  # a later camera's fault
    else:
        shutil.copy(files[30], cam_dir / f"x{files[30].name}")  # the same frame number again
    messages = []
    for n in (1, 2):
        with pytest.raises(InputError) as e:
            load_scene(bad, processes=n)
        messages.append(str(e.value))
    assert messages[0] == messages[1] and pools == [2]
    assert (files[25].name if fault == "malformed" else "already read") in messages[0]


def test_matching_in_two_processes_gives_the_ids_of_one(scene_dir, pools):
    """Tracking, the appearance clustering and the geometry rounds, each in workers: the same ids."""
    results = []
    for n in (1, 2):
        conf = match_people.merge_conf({"processes": n})
        ids, report = match_people.match_scene(load_scene(scene_dir), conf, progress=False)
        results.append((ids, report))
        # tracking, the appearance clustering, each geometry round
        assert pools == [2] * (2 + report["geometry_rounds"]) * (n - 1)
    (ids1, rep1), (ids2, rep2) = results
    assert rep1["cues"] == ["appearance", "geometry"] and rep1["geometry_rounds"] >= 1
    assert ids1.keys() == ids2.keys()
    assert all(np.array_equal(ids1[key], ids2[key]) for key in ids1)
    for key in ("tracking", "counts", "geometry_rounds", "geometry_frames_reclustered", "num_people"):
        assert rep1[key] == rep2[key]
    assert rep1["counts"]["matched"] > 0.9 * rep1["counts"]["detections"]


def test_every_frame_triangulated_in_two_processes_equals_one(scene_dir, pools):
    """The triangulation's frame chunks in workers (chunks of 7 frames, so there are several): the same
    skeletons and counts, value for value."""
    scene = load_scene(scene_dir, features=False)
    identities = read_identities(scene_dir / "gt" / "identities.jsonl")
    cam_from_world = read_gt(scene_dir).cam_from_world
    out = []
    for n in (1, 2):
        conf = reconstruct.merge_conf({"skeleton_source": "dlt", "processes": n})
        out.append(skeletons.triangulate_people(scene, identities, None, None, cam_from_world, conf, chunk_frames=7))
    one, two = out
    assert pools == [2] and one.stats == two.stats
    assert list(one.skeletons) == list(two.skeletons) and len(one.skeletons) == NUM_FRAMES
    for f, people in one.skeletons.items():
        assert list(people) == list(two.skeletons[f])
        for pid, joints in people.items():
            np.testing.assert_array_equal(joints, two.skeletons[f][pid])
    assert np.isfinite(np.stack([j for people in one.skeletons.values() for j in people.values()])).mean() > 0.5


@pytest.mark.parametrize("stage, conf", [(match_people, {"processes": -1}), (reconstruct, {"processes": 1.5})])
def test_a_bad_processes_option_is_refused(stage, conf):
    with pytest.raises(InputError, match="processes"):
        stage.merge_conf(conf)


def _sleep_a_while(x: int) -> int:
    time.sleep(0.5)
    return x


def test_ctrl_c_in_the_parent_ends_the_workers_at_once():
    """SIGINT (as Ctrl-C sends it) while the workers are busy: KeyboardInterrupt at once, no worker left
    (the workers ignore it; a worker interrupted inside the pool's queues once left the parent waiting)."""
    import multiprocessing as mp
    import signal
    import threading

    timer = threading.Timer(1.0, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    start = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        processes.process_map(_sleep_a_while, range(200), 2)
    assert time.monotonic() - start < 5 and mp.active_children() == []
