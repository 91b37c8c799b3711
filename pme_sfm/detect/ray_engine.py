"""Engine ``ray`` of the `detect` stage: detector, pose and re-ID over chunks of (camera, frame range)
on Ray workers, one onnxruntime session set per worker.

A chunk is ``chunk_frames`` processed frames of one camera; its worker decodes that range from the
media file itself (``Media.frames(first=, last=)``: a seek, then sequential decoding), so only the
scene's paths travel to the workers and only the detections travel back. The driver gathers the
chunks' ``{frame: PoseFrame}`` and `detect_people.main` writes them with the local engine's writer,
so both engines write the same ``poses/``.

Faults: a chunk whose worker dies (the process crashed, was killed, its node left) is run again on a
new worker, at most ``MAX_CHUNK_ATTEMPTS`` times in all; each chunk's result is kept once, by chunk
index, so none is lost or duplicated. An error raised by the detection itself (a corrupt video) is
not retried: it stops the stage as it would locally.

Ray is an optional extra (``pip install -e ".[ray]"``); nothing here imports it at module level.
"""
from __future__ import annotations

import logging
import os
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from pme_sfm.errors import InputError, StageError

logger = logging.getLogger(__name__)

MAX_CHUNK_ATTEMPTS = 3  # a chunk whose worker died this often stops the stage: the chunk, not bad luck
# Test hook (tests/test_detect_ray.py): a marker-file path; the first worker to start a chunk creates
# the file and exits at once, as a crashed worker would. Passed to the workers only when set.
CRASH_ENV = "PME_SFM_RAY_CRASH_ONCE"
INSTALL_HINT = 'detect --engine ray needs Ray, which is not installed: pip install -e ".[ray]"'


@dataclass(frozen=True)
class Chunk:
    """One worker task: positions ``first``..``last`` (inclusive, decoding order; the frame index of a
    video; ``last`` None = to the end of the media) of one camera."""

    index: int
    camera: str
    first: int
    last: int | None


def import_ray():
    """The ``ray`` module, or InputError with the install line when the extra is missing."""
    try:
        import ray
    except ImportError:
        raise InputError(INSTALL_HINT) from None
    return ray


def plan_chunks(num_frames: dict[str, int], every: int, max_frames: int | None,
                chunk_frames: int) -> list[Chunk]:
    """Chunks of ``chunk_frames`` processed frames (positions 0, every, 2 every, ...) per camera.

    ``num_frames`` is the media's reported frame count; the last chunk of a camera is open-ended
    (unless ``max_frames`` ends it) so that frames past a wrong count are still read, as in a
    sequential pass.
    """
    chunks: list[Chunk] = []
    for camera, n in num_frames.items():
        processed = -(-max(n, 1) // every)
        if max_frames is not None:
            processed = min(processed, max_frames)
        starts = range(0, processed, chunk_frames)
        for k, start in enumerate(starts):
            end = start + chunk_frames - 1
            if k == len(starts) - 1:
                end = processed - 1 if max_frames is not None and processed == max_frames else None
            chunks.append(Chunk(len(chunks), camera, start * every, None if end is None else end * every))
    return chunks


def detect_chunk(models, chunk: Chunk, media_path: Path, every: int) -> dict:
    """Detect + pose + re-ID on the frames of one chunk -> {frame: PoseFrame}."""
    from pme_sfm.detect.media import open_media

    # The decoder gets the worker's threads too: left to itself FFmpeg decodes ahead on another core, so a
    # "single-threaded" worker would use about 1.13 cores and two of them could not double one.
    media = open_media(media_path, decoder_threads=models.num_threads)
    frames = media.frames(every, first=chunk.first, last=chunk.last)
    return {frame: models.people(chunk.camera, frame, image) for frame, image in frames}


class ChunkWorker:
    """A Ray actor's state: the backends, built once per worker process, run chunk after chunk."""

    def __init__(self, conf: dict, threads: int):
        self.conf, self.threads = conf, threads
        self.models = None

    def start(self) -> str:
        """Build the sessions -> the node's id. A method, not ``__init__``, so that a worker's
        own error (no model file at that path on its node) reaches the driver as that error."""
        import cv2
        import ray

        from pme_sfm.detect.people import Models

        cv2.setNumThreads(self.threads)
        self.models = Models(self.conf, num_threads=self.threads)
        return ray.get_runtime_context().get_node_id()

    def run(self, chunk: Chunk, media_path: str) -> tuple[int, dict, float]:
        """-> (chunk index, {frame: PoseFrame}, CPU seconds this process spent on it)."""
        marker = os.environ.get(CRASH_ENV)
        if marker:
            try:
                os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                pass
            else:
                os._exit(1)  # a crash, not an exception: the process is gone mid-chunk
        cpu = time.process_time()
        frames = detect_chunk(self.models, chunk, Path(media_path), int(self.conf["every"]))
        return chunk.index, frames, time.process_time() - cpu


def _connect(ray, conf: dict) -> bool:
    """Join the cluster at ``ray_address``, or start a local Ray -> whether this call started it."""
    if ray.is_initialized():  # a caller (a notebook, the benchmark) already connected: use that
        return False
    env = {CRASH_ENV: os.environ[CRASH_ENV]} if os.environ.get(CRASH_ENV) else {}
    kwargs = {"runtime_env": {"env_vars": env}} if env else {}
    if conf["ray_address"]:
        logger.info("detect: joining the Ray cluster at %s", conf["ray_address"])
        ray.init(address=conf["ray_address"], logging_level=logging.WARNING, **kwargs)
    else:
        # "local" always starts a new Ray, never joins one that happens to run on this machine.
        cpus = conf["ray_workers"] or os.cpu_count() or 1
        logger.info("detect: starting a local Ray with %d worker slot(s)", cpus)
        ray.init(address="local", num_cpus=cpus, include_dashboard=False, logging_level=logging.WARNING,
                 object_store_memory=256 * 2**20, **kwargs)
    return True


def _kill(ray, actor) -> None:
    try:
        ray.kill(actor)
    except Exception:  # already dead or its node gone: nothing to end
        logger.debug("detect (ray): could not kill a worker", exc_info=True)


def _get(ray, ref):
    """``ray.get`` of a worker's start, with its own error raised as that error (one line for the CLI)."""
    from ray.exceptions import RayActorError, RayTaskError

    try:
        return ray.get(ref)
    except RayTaskError as e:
        raise _task_error(e) from None
    except RayActorError as e:
        raise StageError(f"detect (ray): a worker died while loading the models: {_first_line(e)}") from None


def _first_line(error) -> str:
    return (str(error).strip().splitlines() or [repr(error)])[0]


def _task_error(error):
    """The exception to raise for a chunk whose task raised (not died): the detection's own error."""
    cause = getattr(error, "cause", None)
    if isinstance(cause, (InputError, StageError, OSError)):
        return cause
    what = f"{type(cause).__name__}: {cause}" if cause is not None else _first_line(error)
    return StageError(f"detect (ray): a worker failed: {what.strip().splitlines()[-1]}")


def worker_conf(conf: dict) -> dict:
    """The options the workers get: paths made absolute (a worker's working folder is not the driver's),
    the models folder of $PME_SFM_MODELS made explicit (a cluster's workers do not share the driver's
    environment), no progress bars."""
    out = {**conf, "progress": False}
    models_dir = conf["models_dir"] or os.environ.get("PME_SFM_MODELS")
    if models_dir:
        out["models_dir"] = os.path.abspath(models_dir)
    for key in ("detector_conf", "pose_conf", "reid_conf"):
        out[key] = {k: os.path.abspath(v) if k in ("model", "path") and isinstance(v, str) and os.path.exists(v)
                    else v for k, v in conf[key].items()}
    return out


def detect(media: dict[str, Path], num_frames: dict[str, int], conf: dict) -> dict[str, dict]:
    """Run every chunk of every camera on Ray workers -> {camera: {frame: PoseFrame}}.

    ``media``: {camera: video or image folder}; ``num_frames``: their reported frame counts.
    The paths and ``conf["models_dir"]`` must be readable at the same paths on every worker.
    """
    from pme_sfm.progress import bar as progress_bar

    ray = import_ray()
    chunks = plan_chunks(num_frames, int(conf["every"]), conf["max_frames"], int(conf["chunk_frames"]))
    started = _connect(ray, conf)
    pool = None
    try:
        pool = WorkerPool(ray, conf, _worker_count(ray, conf, len(chunks)))
        logger.info("detect (ray): %d chunk(s) of <= %d frames over %d camera(s) on %d worker(s), "
                    "%d onnxruntime thread(s) each", len(chunks), conf["chunk_frames"], len(media),
                    len(pool.actors), pool.threads)
        total = sum(_planned_frames(c, num_frames[c.camera], conf) for c in chunks)
        bar = progress_bar(None, conf["progress"], total=total, desc="detect (ray)", unit="frame")
        t0 = time.perf_counter()
        paths = {camera: os.path.abspath(path) for camera, path in media.items()}
        results, cpu_s = _run_chunks(ray, pool, chunks, paths, bar)
        bar.close()
        _log_throughput(sum(len(frames) for frames in results.values()), time.perf_counter() - t0, cpu_s,
                        len(pool.actors))
    finally:
        if pool is not None:
            pool.close()
        if started:
            ray.shutdown()
    return merge_chunks(chunks, results)


def _worker_count(ray, conf: dict, num_chunks: int) -> int:
    cpus = max(1, int(ray.cluster_resources().get("CPU", 1)))
    n_workers = conf["ray_workers"] or cpus
    if n_workers > cpus:  # workers that find no CPU would wait for one forever
        logger.warning("detect (ray): %d worker(s) asked for but the cluster has %d CPU(s); using %d",
                       n_workers, cpus, cpus)
        n_workers = cpus
    return min(n_workers, num_chunks)


class WorkerPool:
    """One ``ChunkWorker`` actor per slot; a dead one is replaced by a new actor in the same slot."""

    def __init__(self, ray, conf: dict, n_workers: int):
        self.ray, self.threads = ray, int(conf["threads"]) or 1
        # max_restarts=0: a dead worker is replaced by the driver, which also resubmits its chunk, so
        # a chunk is never run twice at once and its result is taken exactly once.
        self.remote = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(ChunkWorker)
        self.worker_conf = worker_conf(conf)
        self.actors: list = []
        t0 = time.perf_counter()
        ready = []
        for _ in range(n_workers):
            actor = self.remote.remote(self.worker_conf, self.threads)
            self.actors.append(actor)
            ready.append(actor.start.remote())
        nodes = [_get(ray, r) for r in ready]
        logger.info("detect (ray): %d worker(s) ready on %d node(s) in %.1f s", n_workers, len(set(nodes)),
                    time.perf_counter() - t0)

    def replace(self, slot: int) -> None:
        _kill(self.ray, self.actors[slot])
        actor = self.remote.remote(self.worker_conf, self.threads)
        _get(self.ray, actor.start.remote())
        self.actors[slot] = actor

    def close(self) -> None:
        for actor in self.actors:
            _kill(self.ray, actor)


def _run_chunks(ray, pool: WorkerPool, chunks: list[Chunk], paths: dict[str, str], bar) -> tuple[dict, float]:
    """Every chunk once, on the idle workers; a chunk whose worker died runs again (at most
    MAX_CHUNK_ATTEMPTS times). Returns ({chunk index: frames}, CPU-seconds the workers used)."""
    from ray.exceptions import ObjectLostError, RayActorError, RayTaskError, WorkerCrashedError

    # A dead worker, or its node gone with the chunk's result on it: run the chunk again.
    died = (RayActorError, WorkerCrashedError, ObjectLostError)
    queue, idle = deque(chunks), list(range(len(pool.actors)))
    pending: dict = {}  # ObjectRef -> (chunk, worker slot)
    attempts: dict[int, int] = {}
    results: dict[int, dict] = {}
    cpu_s = 0.0
    while queue or pending:
        while queue and idle:
            slot, chunk = idle.pop(), queue.popleft()
            attempts[chunk.index] = attempts.get(chunk.index, 0) + 1
            pending[pool.actors[slot].run.remote(chunk, paths[chunk.camera])] = (chunk, slot)
        done, _ = ray.wait(list(pending), num_returns=1)
        for ref in done:
            chunk, slot = pending.pop(ref)
            idle.append(slot)
            try:
                index, frames, cpu = ray.get(ref)
            except died as e:
                if attempts[chunk.index] >= MAX_CHUNK_ATTEMPTS:
                    raise StageError(f"detect (ray): the worker died on chunk {chunk} "
                                     f"{attempts[chunk.index]} times; last: {_first_line(e)}") from None
                logger.warning("detect (ray): a worker died on camera %s, frames %d..%s; running the chunk "
                               "again on a new worker", chunk.camera, chunk.first,
                               "end" if chunk.last is None else chunk.last)
                pool.replace(slot)
                queue.appendleft(chunk)
                continue
            except RayTaskError as e:
                raise _task_error(e) from None
            if index != chunk.index or index in results:  # cannot happen; never write doubles
                raise StageError(f"detect (ray): chunk {chunk} returned twice or as {index}")
            results[index] = frames
            cpu_s += cpu
            bar.update(len(frames))
    return results, cpu_s


def _log_throughput(n_done: int, wall_s: float, cpu_s: float, n_workers: int) -> None:
    # Cores used on average: far below the worker count means the workers wait for CPU (a shared
    # or oversubscribed machine), not for each other.
    logger.info("detect (ray): %d frames in %.1f s (%.1f frames/s); the workers used %.1f CPU-seconds, "
                "%.2f cores on average", n_done, wall_s, n_done / max(wall_s, 1e-9), cpu_s,
                cpu_s / max(wall_s, 1e-9), extra={"ray_stats": {"frames": n_done, "wall_s": wall_s,
                                                                 "cpu_s": cpu_s, "workers": n_workers}})


def merge_chunks(chunks: list[Chunk], results: dict[int, dict]) -> dict[str, dict]:
    """The chunks' {frame: PoseFrame} per camera; StageError when a chunk is missing or two give one frame."""
    out: dict[str, dict] = {}
    for chunk in chunks:
        if chunk.index not in results:
            raise StageError(f"detect (ray): no result for chunk {chunk}")
        frames = out.setdefault(chunk.camera, {})
        twice = sorted(set(frames) & set(results[chunk.index]))
        if twice:
            raise StageError(f"detect (ray): frames {twice} of camera {chunk.camera} came from two chunks")
        frames.update(results[chunk.index])
    return {camera: dict(sorted(frames.items())) for camera, frames in out.items()}


def _planned_frames(chunk: Chunk, num_frames: int, conf: dict) -> int:
    """Processed frames a chunk should give, from the reported count (for the progress bar)."""
    every = int(conf["every"])
    last = num_frames - 1 if chunk.last is None else min(chunk.last, num_frames - 1)
    return max(0, (last - chunk.first) // every + 1) if last >= chunk.first else 0
