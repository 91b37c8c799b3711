"""Stage `detect`: people, COCO-17 joints and appearance features from each camera's video or images.

Reads ``SCENE/videos/<camera>.<ext>`` or ``SCENE/images/<camera>/<frame>.<ext>``, runs a person
detector, a pose estimator and a re-ID embedder (backends from the ``plugins`` registry), and
writes ``SCENE/poses/<camera>/<frame:06d>.json`` (OpenPose JSON, COCO-17, a "feature" per person).
The poses folder appears only complete (written inside ``atomic_dir``).
"""
from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path


from pme_sfm.atomic import atomic_dir
from pme_sfm.errors import InputError
from pme_sfm.options import BOOL, OBJECT, TEXT, Kind, ListOf, Number, OneOf, merge_options, parse_key_values
from pme_sfm.detect.people import Models
from pme_sfm.scene import PoseFrame, read_cameras, write_pose_frames

logger = logging.getLogger(__name__)

default_conf = {
    "models_dir": None,     # folder with the model files (else $PME_SFM_MODELS); nothing is downloaded
    "detector": "yolox",    # person detector backend (plugins registry name)
    "detector_conf": {},    # options of the detector backend (its default_conf keys)
    "pose": "movenet",      # pose backend: movenet (Lightning), movenet_thunder, rtmpose, precomputed (joints
                            # from disk); Lightning for speed: docs/results.md, "MoveNet Thunder against Lightning"
    "pose_conf": {},        # options of the pose backend
    "reid": None,           # re-ID backend; None = reid_onnx if its model file is found, else color_histogram
    "reid_conf": {},        # options of the re-ID backend
    "every": 1,             # process every N-th frame (frame indices are kept)
    "max_frames": None,     # at most this many processed frames per camera (None = all)
    "max_people": 20,       # keep at most this many detections per frame (highest scores)
    "pose_nms_frac": 0.05,  # drop a pose whose joints repeat a stronger one's within this fraction of
                            # its size (two boxes on one person); None = keep all. Repeats lie within
                            # 0.03, close neighbours 0.1 or more (pizza, pose2sim)
    "cameras": None,        # names of the cameras to process (None = every camera with media)
    "workers": None,        # engine local: cameras processed at once, each on a thread of this process with
                            # its own backends; None = one per CPU core, at most one per camera. On 2 cores
                            # two single-threaded workers beat one 2-thread session (docs/results.md)
    "threads": 0,           # onnxruntime threads per worker (0 = CPU cores / workers; engine ray: 1)
    "engine": "local",      # local: this process, one thread per worker; ray: chunks of frames on Ray workers
                            # (pme_sfm/detect/ray_engine.py; needs the ray extra)
    "ray_address": None,    # engine ray: the cluster to join ("auto", "HOST:6379");
                            # None = start a local Ray
    "ray_workers": None,    # engine ray: workers (one CPU and one set of sessions each); None = the
                            # cluster's CPUs (a local Ray: this machine's cores)
    "chunk_frames": 25,     # engine ray: processed frames per chunk (camera, frame range) of work
    "overwrite": False,     # replace an existing SCENE/poses
    "progress": True,       # a tqdm bar per camera
}


option_constraints = {
    "models_dir": (TEXT, Kind(Path), None),
    "detector": TEXT,
    "detector_conf": OBJECT,
    "pose": TEXT,
    "pose_conf": OBJECT,
    "reid": (TEXT, None),
    "reid_conf": OBJECT,
    "every": Number(1, 10**6, integer=True),
    "max_frames": (Number(1, 10**9, integer=True), None),
    "max_people": Number(1, 1000, integer=True),
    "pose_nms_frac": (Number(0, 1, low_open=True, high_open=True), None),
    "cameras": (ListOf(TEXT, min_length=1), None),
    "workers": (Number(1, 256, integer=True), None),
    "threads": Number(0, 1024, integer=True),
    "engine": OneOf(("local", "ray")),
    "ray_address": (TEXT, None),
    "ray_workers": (Number(1, 10**5, integer=True), None),
    "chunk_frames": Number(1, 10**9, integer=True),
    "overwrite": BOOL,
    "progress": BOOL,
}


def merge_conf(config: dict | None) -> dict:
    return merge_options(config, default_conf, "detect", option_constraints)


def choose_reid(conf: dict) -> str:
    """The re-ID backend: as configured, or reid_onnx when its model file exists, else color_histogram."""
    if conf["reid"]:
        return conf["reid"]
    from pme_sfm import plugins

    cls = plugins.get("reid", "reid_onnx")
    try:
        plugins.resolve_model(conf["reid_conf"].get("model", cls.default_conf["model"]),
                              conf["models_dir"], "re-ID", cls.model_source)
        return "reid_onnx"
    except InputError:
        logger.info("no re-ID model file found; using the weight-free color_histogram features")
        return "color_histogram"


def detect_camera(camera: str, media_path: Path, conf: dict, models: Models | None = None,
                  position: int = 0, size_wh: tuple[int, int] | None = None) -> dict[int, PoseFrame]:
    """All processed frames of one camera -> {frame: PoseFrame}. Decodes each frame once."""
    import time

    from pme_sfm.progress import bar

    from pme_sfm.detect.media import open_media

    media = open_media(media_path)
    info = media.info()
    if size_wh is not None:
        _check_size(camera, info, size_wh)
    if models is None:
        models = Models(conf, num_threads=_threads(conf, 1))
    total = -(-info.num_frames // conf["every"])
    if conf["max_frames"]:
        total = min(total, conf["max_frames"])
    out: dict[int, PoseFrame] = {}
    frames = bar(media.frames(conf["every"], conf["max_frames"]), conf["progress"], total=total, desc=camera,
                 unit="frame", position=position, leave=True)
    wall_s, cpu_s = time.perf_counter(), time.thread_time()
    for frame, image in frames:
        out[frame] = models.people(camera, frame, image)
    wall_s, cpu_s = time.perf_counter() - wall_s, time.thread_time() - cpu_s
    # CPU time of this thread: all of the camera's work when onnxruntime runs on 1 thread (the default with
    # one worker per core), except the video decoder's own threads; tools/bench_detect.py reads these figures.
    logger.info("detect: %s: %d frames in %.1f s (%.1f frames/s, %.1f frames per CPU-second of its thread)", camera,
                len(out), wall_s, len(out) / max(wall_s, 1e-9), len(out) / max(cpu_s, 1e-9),
                extra={"camera_stats": {"camera": camera, "frames": len(out), "wall_s": wall_s, "cpu_s": cpu_s,
                                        "threads": models.num_threads}})
    return out


def _check_size(camera: str, info, size_wh: tuple[int, int]) -> None:
    if (info.width, info.height) != tuple(size_wh):
        raise InputError(f"{info.path}: frames are {info.width}x{info.height} but cameras.json gives "
                         f"camera {camera!r} as {size_wh[0]}x{size_wh[1]}; the intrinsics must belong to "
                         "the frames")


def local_workers(conf: dict, num_cameras: int) -> int:
    """Cameras the local engine processes at once: ``workers``, or one per CPU core; at most one per camera."""
    return max(1, min(conf["workers"] or os.cpu_count() or 1, num_cameras))


def _threads(conf: dict, workers: int) -> int:
    return int(conf["threads"]) or max(1, (os.cpu_count() or 1) // workers)


def main(scene_dir: str | Path, config: dict | None = None) -> Path:
    """Detect people in every camera of ``scene_dir`` -> the written ``scene_dir/poses`` folder."""
    from pme_sfm.detect.media import check_alignment, open_media

    conf = merge_conf(config)
    if conf["engine"] == "ray":
        from pme_sfm.detect.ray_engine import import_ray

        import_ray()  # the install line before any work
    root = Path(scene_dir)
    cameras, media = _cameras_with_media(root, conf)
    poses_dir = root / "poses"
    if poses_dir.exists() and not conf["overwrite"]:
        raise FileExistsError(f"{poses_dir} exists (use --overwrite to replace it)")
    infos = {cam: open_media(p).info() for cam, p in media.items()}
    for cam, info in infos.items():  # fail before any detection work
        _check_size(cam, info, (cameras[cam].width, cameras[cam].height))
    check_alignment(infos)
    conf["reid"] = choose_reid(conf)
    workers = 1 if conf["engine"] == "ray" else local_workers(conf, len(media))
    # Built here first so missing or wrong model files fail before any decoding.
    models = Models(conf, num_threads=_threads(conf, workers))
    logger.info("detect: %d camera(s), detector %s, pose %s, re-ID %s", len(media),
                None if models.detector is None else conf["detector"], conf["pose"], conf["reid"])
    sizes = {cam: (cameras[cam].width, cameras[cam].height) for cam in media}
    results = _detect_all(media, infos, sizes, conf, models)
    with atomic_dir(poses_dir, overwrite=conf["overwrite"], inputs=media.values()) as tmp:
        for cam, frames in results.items():
            write_pose_frames(tmp / cam, frames)
    n_people = sum(len(pf) for frames in results.values() for pf in frames.values())
    logger.info("detect: wrote %s (%d frames, %d person detections)", poses_dir,
                sum(len(f) for f in results.values()), n_people)
    return poses_dir


def _cameras_with_media(root: Path, conf: dict) -> tuple[dict, dict[str, Path]]:
    """cameras.json and {camera: media path} of the cameras to detect in (``conf["cameras"]`` or all)."""
    from pme_sfm.detect.media import scene_media

    if not root.is_dir():
        raise InputError(f"{root}: scene folder not found")
    cameras = read_cameras(root / "cameras.json")
    media = scene_media(root)
    if not media:
        raise InputError(f"{root}: no media; expected videos/<camera>.<ext> or images/<camera>/<frame>.<ext>")
    missing = sorted(set(media) - set(cameras))
    if missing:
        raise InputError(f"{root / 'cameras.json'}: no entry for camera(s) {missing} that have media "
                         f"({', '.join(str(media[c]) for c in missing)}); add their intrinsics")
    if conf["cameras"] is not None:
        unknown = sorted(set(conf["cameras"]) - set(media))
        if unknown:
            raise InputError(f"detect: camera(s) {unknown} have no media in {root}; with media: {sorted(media)}")
        media = {c: media[c] for c in conf["cameras"]}
    for cam in sorted(set(cameras) - set(media)):
        logger.warning("camera %r is in cameras.json but has no video or images; it gets no poses", cam)
    return cameras, media


def _detect_all(media: dict[str, Path], infos: dict, sizes: dict, conf: dict, models) -> dict[str, dict]:
    """{camera: {frame: PoseFrame}} on the chosen engine: Ray, or this process (one thread per local worker)."""
    if conf["engine"] == "ray":
        from pme_sfm.detect import ray_engine

        del models  # each Ray worker builds its own sessions
        return ray_engine.detect(media, {cam: info.num_frames for cam, info in infos.items()}, conf)
    workers = local_workers(conf, len(media))
    if workers == 1:
        return {cam: detect_camera(cam, path, conf, models, position=0, size_wh=sizes[cam])
                for cam, path in media.items()}
    import queue
    from concurrent.futures import ThreadPoolExecutor

    # Threads, not processes: onnxruntime and OpenCV release the GIL, and nearly all of a frame's time is
    # inside onnxruntime (docs/results.md), so threads use the cores as processes would without their
    # start-up (about 1 CPU-second each). Each worker has its own backends (plugins need not be
    # thread-safe), all built here, before any decoding.
    idle = queue.SimpleQueue()
    idle.put(models)
    for _ in range(workers - 1):
        idle.put(Models(conf, num_threads=models.num_threads))

    def run(position: int, cam: str) -> dict:
        worker_models = idle.get()
        try:
            return detect_camera(cam, media[cam], conf, worker_models, position=position, size_wh=sizes[cam])
        finally:
            idle.put(worker_models)

    pool = ThreadPoolExecutor(workers, thread_name_prefix="detect")
    try:
        futures = {cam: pool.submit(run, pos, cam) for pos, cam in enumerate(media)}
        return {cam: future.result() for cam, future in futures.items()}
    finally:  # after an error, cameras not yet started are not started
        pool.shutdown(wait=True, cancel_futures=True)


# ----------------------------------------------------------------------------- CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", type=Path, help="scene folder with cameras.json and videos/ or images/")
    parser.add_argument("--models-dir", type=Path, default=None,
                        help="folder with the ONNX model files (default: $PME_SFM_MODELS)")
    parser.add_argument("--detector", default=default_conf["detector"], help="person detector backend")
    parser.add_argument("--pose", default=default_conf["pose"],
                        help="pose backend: movenet (MoveNet Lightning, 192 px crops), movenet_thunder (MoveNet "
                             "Thunder, 256 px crops of its own crop_scale: more accurate joints, about twice "
                             "Lightning's CPU time; docs/results.md), rtmpose, precomputed (joints from disk)")
    parser.add_argument("--reid", default=None,
                        help="re-ID backend (reid_onnx, color_histogram); default: reid_onnx when its model "
                             "file is in the models folder, else color_histogram")
    for kind in ("detector", "pose", "reid"):
        parser.add_argument(f"--{kind}-conf", action="append", metavar="KEY=VALUE",
                            help=f"an option of the {kind} backend, e.g. model=FILE (repeatable)")
    parser.add_argument("--workers", type=int, default=None,
                        help="engine local: cameras processed at once, each on its own thread and backends "
                             "(default: one per CPU core, at most one per camera)")
    parser.add_argument("--engine", choices=("local", "ray"), default=default_conf["engine"],
                        help="local: this machine; ray: chunks of frames on Ray workers "
                             '(pip install -e ".[ray]")')
    parser.add_argument("--ray-address", default=None,
                        help="engine ray: the cluster to join (auto, HOST:6379); "
                             "default: start a local Ray")
    parser.add_argument("--ray-workers", type=int, default=None,
                        help="engine ray: number of workers (default: the cluster's CPUs)")
    parser.add_argument("--chunk-frames", type=int, default=default_conf["chunk_frames"],
                        help="engine ray: processed frames per chunk of work")
    parser.add_argument("--every", type=int, default=1, help="process every N-th frame")
    parser.add_argument("--max-frames", type=int, default=None, help="at most N processed frames per camera")
    parser.add_argument("--cameras", nargs="+", default=None, help="only these cameras")
    parser.add_argument("--pose-nms-frac", type=float, default=default_conf["pose_nms_frac"],
                        help="drop poses repeating a stronger one within this fraction of their size "
                             "(default 0.05; 0 keeps every pose)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing SCENE/poses")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def options_from_flags(args: argparse.Namespace) -> dict:
    return {
        "models_dir": args.models_dir, "detector": args.detector, "pose": args.pose, "reid": args.reid,
        "detector_conf": parse_key_values(args.detector_conf, "--detector-conf"),
        "pose_conf": parse_key_values(args.pose_conf, "--pose-conf"),
        "reid_conf": parse_key_values(args.reid_conf, "--reid-conf"),
        "workers": args.workers, "every": args.every, "max_frames": args.max_frames,
        "engine": args.engine, "ray_address": args.ray_address, "ray_workers": args.ray_workers,
        "chunk_frames": args.chunk_frames,
        "cameras": args.cameras, "overwrite": args.overwrite, "progress": not args.no_progress,
        "pose_nms_frac": args.pose_nms_frac or None,
    }


def cli(args: argparse.Namespace) -> int:
    from pme_sfm.options import command_line_options

    out = main(args.scene, command_line_options(args, options_from_flags))
    logger.info("poses written to %s", out)
    return 0
