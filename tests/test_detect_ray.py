"""The Ray engine of `detect`: chunk planning, chunk decoding = sequential decoding, the same poses/
as the local engine on real Pose2Sim video, a killed worker's chunk retried, and the one-line
message without Ray."""
from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_path
from pme_sfm.detect import detect_people
from pme_sfm.detect.ray_engine import CRASH_ENV, Chunk, merge_chunks, plan_chunks
from pme_sfm.errors import InputError, StageError
from pme_sfm.detect.media import open_media
from test_detect import VIDEO_SIZES, video_scene, write_cameras  # noqa: F401 (video_scene: a fixture)


def _positions(chunk: Chunk, n: int, every: int) -> list[int]:
    last = n - 1 if chunk.last is None else chunk.last
    return [p for p in range(chunk.first, last + 1) if p % every == 0]


@pytest.mark.parametrize("n, every, max_frames, chunk_frames", [
    (100, 1, None, 25), (100, 1, None, 30), (100, 3, None, 7), (100, 3, 10, 4), (5, 1, None, 25),
    (1, 1, None, 1), (100, 7, 100, 5), (12, 1, 12, 5)])
def test_chunks_cover_every_processed_frame_once(n, every, max_frames, chunk_frames):
    chunks = plan_chunks({"a": n, "b": n + 1}, every, max_frames, chunk_frames)
    assert [c.index for c in chunks] == list(range(len(chunks)))
    for cam, count in (("a", n), ("b", n + 1)):
        mine = [c for c in chunks if c.camera == cam]
        got = [p for c in mine for p in _positions(c, count, every)]
        want = [p for p in range(count) if p % every == 0][:max_frames]
        assert got == want  # each processed frame in exactly one chunk, in order
        assert all(len(_positions(c, count, every)) <= chunk_frames for c in mine)
        # the last chunk reads on past a wrong frame count, unless max_frames ends the camera
        assert (mine[-1].last is None) == (max_frames is None or len(want) < max_frames)


def test_merge_chunks_refuses_a_missing_or_doubled_frame():
    chunks = [Chunk(0, "a", 0, 4), Chunk(1, "a", 5, None)]
    assert list(merge_chunks(chunks, {0: {0: "x", 3: "y"}, 1: {5: "z"}})["a"]) == [0, 3, 5]
    with pytest.raises(StageError, match="no result for chunk"):
        merge_chunks(chunks, {0: {0: "x"}})
    with pytest.raises(StageError, match="two chunks"):
        merge_chunks(chunks, {0: {0: "x"}, 1: {0: "x"}})


@pytest.mark.slow
@pytest.mark.parametrize("cam", sorted(VIDEO_SIZES))
def test_a_chunk_decodes_the_frames_of_a_sequential_pass(cam):
    """Workers seek to their chunk and decode on one thread: the pixels must be those of the local
    engine's decoding from frame 0 (FFmpeg's own thread count)."""
    import cv2

    path = shared_path("data", "pose2sim_single", "videos", f"{cam}.mp4")
    media = open_media(path)
    every = 3
    sequential = dict(media.frames(every))
    chunks = plan_chunks({cam: media.info().num_frames}, every, None, 7)
    assert len(chunks) == 5
    worker_media = open_media(path, decoder_threads=1)
    cap = worker_media._open()
    assert cap.get(cv2.CAP_PROP_N_THREADS) == 1
    cap.release()
    seen = []
    for chunk in chunks:
        for frame, image in worker_media.frames(every, first=chunk.first, last=chunk.last):
            assert np.array_equal(image, sequential[frame]), (chunk, frame)
            seen.append(frame)
    assert seen == sorted(sequential)
    # a range starting between processed frames begins at the next one
    assert [f for f, _ in media.frames(every, first=50, last=60)] == [51, 54, 57, 60]


def test_a_chunk_of_an_image_sequence(tmp_path):
    import cv2

    folder = tmp_path / "seq"
    folder.mkdir()
    for f in (3, 7, 10, 12, 20):
        cv2.imwrite(str(folder / f"img{f:04d}.png"), np.full((8, 6, 3), f, np.uint8))
    media = open_media(folder)
    assert [(f, int(im[0, 0, 0])) for f, im in media.frames(first=1, last=3)] == [(7, 7), (10, 10), (12, 12)]
    assert [f for f, _ in media.frames(every=2, first=1)] == [10, 20]


@pytest.mark.parametrize("key, value", [("engine", "spark"), ("ray_workers", 0), ("ray_workers", 1.5),
                                        ("chunk_frames", 0), ("chunk_frames", True), ("ray_address", "")])
def test_ray_options_are_checked(key, value):
    with pytest.raises(InputError, match=key):
        detect_people.merge_conf({key: value})


def test_engine_ray_without_ray_is_one_line(video_scene, monkeypatch, caplog):
    from pme_sfm import cli

    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with caplog.at_level(logging.ERROR):
        code = cli.main(["detect", str(video_scene), "--engine", "ray", "--no-progress"])
    assert code == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == ['detect --engine ray needs Ray, which is not installed: pip install -e ".[ray]"']
    assert not (video_scene / "poses").exists()


def _pose_files(poses: Path) -> dict[str, bytes]:
    return {str(p.relative_to(poses)): p.read_bytes() for p in sorted(poses.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_ray_engine_writes_the_local_poses_even_when_a_worker_dies(video_scene, tmp_path, monkeypatch, caplog):
    """2 cameras x 16 frames in chunks of 5 (4 per camera, the last short) on 2 workers: the same
    files, byte for byte, as the local engine with the same onnxruntime threads (1); then again with
    a worker that dies on its first chunk: the chunk is run again, nothing lost or doubled."""
    pytest.importorskip("ray", reason='the Ray engine needs the ray extra: pip install -e ".[ray]"')
    models_dir = shared_path("models")
    conf = {"models_dir": models_dir, "max_frames": 16, "progress": False, "threads": 1}
    local = _pose_files(detect_people.main(video_scene, conf))
    assert len(local) == 2 * 16 + 1  # + the .pme_sfm_output marker
    ray_conf = {**conf, "engine": "ray", "ray_workers": 2, "chunk_frames": 5, "overwrite": True}
    assert _pose_files(detect_people.main(video_scene, ray_conf)) == local

    marker = tmp_path / "crashed"
    monkeypatch.setenv(CRASH_ENV, str(marker))
    with caplog.at_level(logging.WARNING, logger="pme_sfm.detect.ray_engine"):
        assert _pose_files(detect_people.main(video_scene, ray_conf)) == local
    assert marker.exists()  # a worker did exit mid-chunk
    died = [r.getMessage() for r in caplog.records if "worker died" in r.getMessage()]
    assert len(died) == 1 and "running the chunk again" in died[0]


def test_run_passes_the_engine_and_its_options_to_detect(tmp_path):
    import argparse
    import json

    from pme_sfm import pipeline

    config = tmp_path / "run.json"
    config.write_text(json.dumps({"detect": {"ray_address": "auto", "ray_workers": 4, "chunk_frames": 10}}))
    parser = argparse.ArgumentParser()
    pipeline.add_run_arguments(parser)
    args = parser.parse_args([str(tmp_path), "-o", str(tmp_path / "out"), "--engine", "ray",
                              "--config", str(config)])
    conf = pipeline.merge_conf(pipeline._run_config(args))
    assert conf["detect"] == {"ray_address": "auto", "ray_workers": 4, "chunk_frames": 10, "engine": "ray"}
    with pytest.raises(InputError, match="chunk_frames"):
        pipeline.merge_conf({"detect": {"chunk_frames": 0}})


@pytest.mark.slow
def test_ray_engine_joins_a_running_cluster(video_scene, tmp_path, caplog):
    """Another process runs a Ray cluster of 2 CPUs; `ray_address` joins it, uses at most 2 workers (not
    3 of which one would wait forever) and leaves it running."""
    import subprocess
    import textwrap

    pytest.importorskip("ray", reason='the Ray engine needs the ray extra: pip install -e ".[ray]"')
    models_dir = shared_path("models")
    head = subprocess.Popen([sys.executable, "-c", textwrap.dedent("""
        import sys, ray
        ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=256 * 2**20)
        print(ray.get_runtime_context().gcs_address, flush=True)
        sys.stdin.read()  # until the test closes it
        ray.shutdown()
        """)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        address = head.stdout.readline().strip()
        assert address, "the head process did not start Ray"
        conf = {"models_dir": models_dir, "max_frames": 6, "progress": False, "threads": 1}
        local = _pose_files(detect_people.main(video_scene, conf))
        with caplog.at_level(logging.WARNING, logger="pme_sfm.detect.ray_engine"):
            joined = detect_people.main(video_scene, {**conf, "engine": "ray", "ray_address": address,
                                                      "ray_workers": 3, "chunk_frames": 4, "overwrite": True})
        assert _pose_files(joined) == local
        assert "3 worker(s) asked for but the cluster has 2 CPU(s); using 2" in caplog.text
        assert head.poll() is None  # the cluster is still up: a joined cluster is not ours to stop
    finally:
        head.stdin.close()
        head.wait(timeout=60)


def test_workers_get_absolute_paths_and_the_models_folder_of_the_environment(tmp_path, monkeypatch):
    from pme_sfm.detect.ray_engine import worker_conf

    (tmp_path / "keypoints").mkdir()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PME_SFM_MODELS", "models")
    conf = detect_people.merge_conf({"pose": "precomputed", "pose_conf": {"path": "keypoints"},
                                     "reid_conf": {"model": "reid.onnx"}})
    out = worker_conf(conf)
    assert out["models_dir"] == str(tmp_path / "models") and out["progress"] is False
    assert out["pose_conf"] == {"path": str(tmp_path / "keypoints")}
    assert out["reid_conf"] == {"model": "reid.onnx"}  # a name to find in the models folder stays a name


def test_a_workers_own_error_comes_back_as_that_error():
    from pme_sfm.detect.ray_engine import _task_error

    class FakeTaskError(Exception):  # what ray.get raises: the worker's exception as .cause
        def __init__(self, cause):
            super().__init__("Traceback (most recent call last):\n  ...\n" + str(cause))
            self.cause = cause

    own = InputError("/data/models/yolox_nano.onnx: model file not found")
    assert _task_error(FakeTaskError(own)) is own
    other = _task_error(FakeTaskError(ZeroDivisionError("division by zero")))
    assert isinstance(other, StageError)
    assert str(other) == "detect (ray): a worker failed: ZeroDivisionError: division by zero"
