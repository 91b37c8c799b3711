"""Throughput of the `detect` stage per step (decode, detect, pose, re-ID) on real videos.

Prints a markdown table of frames per second (1 / median seconds per frame) per camera.

    .venv/bin/python tools/bench_detect.py --models-dir ../shared/models \
        --videos ../shared/data/pose2sim_single/videos --frames 30 --threads 2

With ``--ray-workers N [N ...]`` it times the whole stage (`detect_people.main` on a scene of those
videos, every frame) instead: the local engine with the default settings, then the Ray engine with
N single-threaded workers (one local Ray, started once and not timed), ``--runs`` times each, and
prints the medians, frames/s and the speed-up over the first N:

    .venv/bin/python tools/bench_detect.py --models-dir ../shared/models \
        --videos ../shared/data/pose2sim_single/videos --ray-workers 1 2 --runs 3

With ``--local A [B ...]`` it times the whole stage on the local engine with its default settings (one
worker thread per core, each with single-threaded sessions) for each pose backend in turn, ``--runs`` times,
and prints per camera its frames/s (that camera's frames over the seconds from its first frame to its last,
decoding included, while the engine runs all the cameras) and its frames per CPU-second (the same frames over
the CPU time of the thread that ran them, the video decoder's own threads not counted); ``--local-settings default old`` adds the earlier default (one
worker, onnxruntime on every core) as a second setting:

    .venv/bin/python tools/bench_detect.py --models-dir ../shared/models \
        --videos ../shared/data/pose2sim_single/videos --local movenet movenet_thunder --runs 3

With ``--compare-poses A B ...`` it runs detect + pose + re-ID with each pose backend in turn on every
decoded frame (one onnxruntime thread) and prints frames per CPU-second of this process (1 / median
CPU seconds per frame): on a machine shared with other jobs the wall time says more about them than
about the models, the CPU time much less, and the backends alternate frame by frame:

    .venv/bin/python tools/bench_detect.py --models-dir ../shared/models \
        --videos ../shared/data/pose2sim_single/videos --frames 20 --compare-poses movenet movenet_thunder

``--before`` adds, per pose backend, the same backend on a plain onnxruntime session (as before
``plugins.FOLD_INT8_WEIGHTS``), so the table gives the speed-up of that change on the same frames.

With ``--sessions`` it times single session calls on real person crops, the variants in turn: each pose
model on the plain and on the folded session, and the re-ID model one crop per call (as run) against all the
crops of a frame in one call on a copy whose batch axis is made symbolic; it prints CPU ms per call and the
largest output difference:

    .venv/bin/python tools/bench_detect.py --models-dir ../shared/models \
        --videos ../shared/data/pose2sim_single/videos --frames 10 --sessions
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from pme_sfm.detect.detect_people import default_conf  # noqa: E402
from pme_sfm.detect.people import Models  # noqa: E402
from pme_sfm.detect.media import open_media  # noqa: E402

logger = logging.getLogger("bench_detect")


def bench_video(path: Path, models: Models, frames: int) -> dict[str, list[float]]:
    timings: dict[str, list[float]] = {"decode": []}
    people = []
    it = open_media(path).frames(max_frames=frames)
    while True:
        t0 = time.perf_counter()
        try:
            frame, image = next(it)
        except StopIteration:
            break
        timings["decode"].append(time.perf_counter() - t0)
        people.append(len(models.people(path.stem, frame, image, timings)))
    timings["people"] = people
    return timings


def make_scene(videos: list[Path], root: Path) -> Path:
    """A scene folder of symlinks to the videos, with cameras.json of their decoded sizes."""
    import json

    (root / "videos").mkdir(parents=True)
    cams = {}
    for video in videos:
        (root / "videos" / video.name).symlink_to(video.resolve())
        info = open_media(video).info()
        f = 1.1 * max(info.width, info.height)
        cams[video.stem] = {"model": "PINHOLE", "width": info.width, "height": info.height,
                            "params": [f, f, (info.width - 1) / 2, (info.height - 1) / 2]}
    (root / "cameras.json").write_text(json.dumps({"cameras": cams}))
    return root


def cpu_jiffies() -> tuple[int, int] | None:
    """(busy, total) CPU time of the whole machine from /proc/stat, or None off Linux."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


class StatsHandler(logging.Handler):
    """Keeps the figures the detect stage logs as the ``field`` attribute of its records: "ray_stats" (the Ray
    engine's per run: wall time, the workers' CPU-seconds) or "camera_stats" (the local engine's per camera:
    frames, wall and CPU seconds)."""

    def __init__(self, field: str):
        super().__init__()
        self.field = field
        self.stats: list[dict] = []

    def emit(self, record):
        if hasattr(record, self.field):
            self.stats.append(getattr(record, self.field))


def bench_engines(args, videos: list[Path]) -> int:
    import os
    import statistics
    import tempfile

    import ray

    from pme_sfm.detect import detect_people

    frames = {v.stem: min(open_media(v).info().num_frames, args.frames or 10**9) for v in videos}
    n_frames = sum(frames.values())
    base = {"models_dir": args.models_dir, "reid": args.reid, "pose": args.pose, "progress": False,
            "overwrite": True, "max_frames": args.frames}
    from pme_sfm.detect.detect_people import local_workers

    n_local = local_workers(detect_people.merge_conf({}), len(videos))
    runs = [] if args.skip_local else [
        ("local", f"default ({n_local} worker thread(s) x {max(1, (os.cpu_count() or 1) // n_local)} "
                  "onnxruntime thread(s))", {})]
    runs += [("ray", f"{n} worker(s) x 1 thread", {"engine": "ray", "ray_workers": n, "threads": 1,
                                                    "chunk_frames": args.chunk_frames})
             for n in args.ray_workers]
    ray.init(address="local", num_cpus=max(args.ray_workers), include_dashboard=False,
             logging_level=logging.WARNING, object_store_memory=256 * 2**20)
    rows = []
    load = [os.getloadavg()[0]]
    handler = StatsHandler("ray_stats")
    logging.getLogger("pme_sfm.detect.ray_engine").addHandler(handler)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            scene = make_scene(videos, Path(tmp) / "scene")
            figures = {what: ([], [], []) for _, what, _ in runs}  # times, cores busy, cores used
            # Round-robin over the settings, so that a change in the machine's load (other users of a
            # shared machine) falls on every setting alike.
            for _, (engine, what, conf) in ((r, s) for r in range(args.runs) for s in runs):
                times, busy, used = figures[what]
                j0, t0 = cpu_jiffies(), time.perf_counter()
                detect_people.main(scene, {**base, **conf})
                times.append(time.perf_counter() - t0)
                j1 = cpu_jiffies()
                if j0 and j1:  # cores busy on the whole machine (ours and everyone else's)
                    busy.append((j1[0] - j0[0]) / max(j1[1] - j0[1], 1) * (os.cpu_count() or 1))
                if engine == "ray" and handler.stats:
                    st = handler.stats.pop()
                    used.append(st["cpu_s"] / st["wall_s"])
                logger.info("%s %s: %.1f s", engine, what, times[-1])
            for engine, what, _ in runs:
                times, busy, used = figures[what]
                rows.append((engine, what, times, statistics.median(times), busy, used))
    finally:
        ray.shutdown()
    load.append(os.getloadavg()[0])
    ray_rows = [r for r in rows if r[0] == "ray"]
    print(f"\n{len(videos)} cameras x {n_frames // len(videos)} frames ({n_frames} frames), pose {args.pose}, "
          f"re-ID {args.reid}, chunks of {args.chunk_frames} frames; time of `detect_people.main` "
          f"(decode + detect + pose + re-ID + write; Ray started once beforehand), {args.runs} runs each, "
          f"the settings in turn; "
          f"{os.cpu_count()} CPU cores, 1-minute load average {load[0]:.1f} before, {load[1]:.1f} after\n")
    print("| engine | workers | runs (s) | median (s) | frames/s (all cameras) | "
          f"speed-up vs {ray_rows[0][1].split(' ')[0]} Ray worker(s) | cores used by the workers | "
          "cores busy on the machine |")
    print("|---|---|---|---|---|---|---|---|")
    for engine, what, times, med, busy, used in rows:
        speed = f"{ray_rows[0][3] / med:.2f}x" if engine == "ray" else "-"
        print(f"| {engine} | {what} | {', '.join(f'{t:.1f}' for t in times)} | {med:.1f} | "
              f"{n_frames / med:.1f} | {speed} | {', '.join(f'{u:.2f}' for u in used) or '-'} | "
              f"{', '.join(f'{b:.2f}' for b in busy) or '-'} |")
    print(f"\ncores used by the workers (per run): their CPU-seconds over the time from the first chunk to the "
          f"last; cores busy on the machine (per run, of {os.cpu_count()}): /proc/stat over the whole run, every "
          "process included")
    return 0


def plain_pose_session(models: Models) -> None:
    """Give ``models``' pose backend the onnxruntime session it had before ``FOLD_INT8_WEIGHTS``."""
    from pme_sfm import plugins

    models.pose.session = plugins.onnx_session(models.pose.model_path,
                                               {"image": (4, "tensor(uint8)", {0: 1, 3: 3})}, 1)


def bench_poses(args, videos: list[Path]) -> int:
    """Frames per CPU-second of detect + pose + re-ID per pose backend, the backends alternating per frame."""
    models = {}
    for pose in args.compare_poses:
        conf = {**default_conf, "models_dir": args.models_dir, "reid": args.reid, "pose": pose}
        if args.before:
            models[f"{pose} before"] = Models(conf, num_threads=1)
            plain_pose_session(models[f"{pose} before"])
        models[pose] = Models(conf, num_threads=1)
    print(f"\nframes per CPU-second (1 / median CPU seconds per frame of detect + pose + re-ID on one core; decoding "
          f"not counted), 1 onnxruntime thread, re-ID {args.reid}, {args.frames} frames per camera"
          + ("; 'before': the pose model on a plain onnxruntime session" if args.before else "") + "\n")
    ratios = ([f"{p} after/before" for p in args.compare_poses] if args.before else []) + \
        ([f"{args.compare_poses[-1]}/{args.compare_poses[0]}"] if len(args.compare_poses) > 1 else [])
    print("| camera | people/frame | " + " | ".join(list(models) + ratios) + " |")
    print("|---|---|" + "---|" * (len(models) + len(ratios)))
    for video in videos:
        cpu_s = {name: [] for name in models}
        people = []
        for frame, image in open_media(video).frames(max_frames=args.frames):
            for name, m in models.items():
                t0 = time.process_time()
                people.append(len(m.people(video.stem, frame, image)))
                cpu_s[name].append(time.process_time() - t0)
        fps = {name: 1 / float(np.median(cpu_s[name])) for name in models}
        ratio = ([fps[p] / fps[f"{p} before"] for p in args.compare_poses] if args.before else []) + \
            ([fps[args.compare_poses[-1]] / fps[args.compare_poses[0]]] if len(args.compare_poses) > 1 else [])
        print(f"| {video.stem} | {np.mean(people):.1f} | " + " | ".join(f"{v:.1f}" for v in fps.values())
              + "".join(f" | {r:.2f}" for r in ratio) + " |")
    return 0


LOCAL_SETTINGS = {
    "default": {},  # one worker thread per core, each with single-threaded sessions
    "old": {"workers": 1, "threads": 0},  # the default before: one worker, onnxruntime on every core
}


def bench_local(args, videos: list[Path]) -> int:
    """Per-camera frames/s of `detect_people.main` on the local engine, pose backends (and settings) in turn."""
    import os
    import statistics
    import tempfile

    from pme_sfm.detect import detect_people

    handler = StatsHandler("camera_stats")
    logging.getLogger("pme_sfm.detect.detect_people").addHandler(handler)
    variants = [(pose, setting) for pose in args.local for setting in args.local_settings]
    per_camera = {v: {} for v in variants}  # variant -> camera -> [(fps wall, fps per CPU-s)]
    totals = {v: [] for v in variants}
    load = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory() as tmp:
        scene = make_scene(videos, Path(tmp) / "scene")
        for _, (pose, setting) in ((r, v) for r in range(args.runs) for v in variants):
            conf = {"models_dir": args.models_dir, "reid": args.reid, "pose": pose, "progress": False,
                    "overwrite": True, "max_frames": args.frames, **LOCAL_SETTINGS[setting]}
            t0 = time.perf_counter()
            detect_people.main(scene, conf)
            totals[(pose, setting)].append(time.perf_counter() - t0)
            for st in handler.stats:
                per_camera[(pose, setting)].setdefault(st["camera"], []).append(
                    (st["frames"] / st["wall_s"], st["frames"] / st["cpu_s"], st["frames"], st["threads"]))
            handler.stats.clear()
            logger.info("%s %s: %.1f s", pose, setting, totals[(pose, setting)][-1])
    load.append(os.getloadavg()[0])
    cams = [v.stem for v in videos]
    print(f"\nlocal engine (`detect_people.main`: decode + detect + pose + re-ID + write), {len(cams)} cameras, "
          f"re-ID {args.reid}, {args.runs} runs per setting in turn, medians; {os.cpu_count()} CPU cores, 1-minute "
          f"load average {load[0]:.1f} before, {load[1]:.1f} after. Per camera: frames/s = its frames / the "
          "seconds from its first frame to its last while the engine runs every camera; CPU = its frames / the "
          "CPU-seconds of the thread that ran it (all of its work when onnxruntime has 1 thread, but not the "
          "video decoder's own threads)\n")
    print("| pose | setting | " + " | ".join(f"{c} frames/s (per CPU-s)" for c in cams)
          + " | slowest camera frames/s | stage (s) | frames/s all cameras |")
    print("|---|---|" + "---|" * (len(cams) + 3))
    for (pose, setting), by_cam in per_camera.items():
        cells, slowest = [], float("inf")
        for c in cams:
            runs = by_cam.get(c, [])
            wall = statistics.median(r[0] for r in runs)
            cpu = statistics.median(r[1] for r in runs)
            # With several onnxruntime threads the thread's CPU time misses the pool's: no per-CPU figure.
            cells.append(f"{wall:.1f} ({cpu:.1f})" if runs[0][3] == 1 else f"{wall:.1f} (-)")
            slowest = min(slowest, wall)
        n_frames = sum(by_cam[c][0][2] for c in cams)
        med = statistics.median(totals[(pose, setting)])
        label = setting if setting != "default" else "default"
        threads = {r[3] for c in cams for r in by_cam[c]}
        print(f"| {pose} | {label} ({'/'.join(map(str, sorted(threads)))} onnxruntime thread(s) per worker) | "
              + " | ".join(cells) + f" | {slowest:.1f} | {med:.1f} | {n_frames / med:.1f} |")
    return 0


def bench_sessions(args, videos: list[Path]) -> int:
    """CPU ms per session call on real person crops: plain vs folded pose sessions, re-ID per crop vs batched."""
    import onnx
    import onnxruntime as ort

    from pme_sfm import plugins
    from pme_sfm.plugins.movenet import crop_people
    from pme_sfm.plugins.reid_onnx import crop_boxes

    detector = plugins.create("detector", "yolox", models_dir=args.models_dir, num_threads=1)
    images, boxes = [], []
    for video in videos:
        for _, image in open_media(video).frames(max_frames=args.frames):
            images.append(image)
            boxes.append(detector(image))
    variants = {}  # name -> (function of (image, boxes) -> output, people per call)
    for pose in ("movenet", "movenet_thunder"):
        backend = plugins.create("pose", pose, models_dir=args.models_dir, num_threads=1)
        plain = plugins.onnx_session(backend.model_path, {"image": (4, "tensor(uint8)", {0: 1, 3: 3})}, 1)
        name = backend.session.get_inputs()[0].name

        def crops_of(image, b, backend=backend):
            h, w = backend.input_hw
            return np.ascontiguousarray(crop_people(image, b, (w, h), backend.conf["crop_scale"])[0][..., ::-1])

        for label, sess in (("plain", plain), ("folded (FOLD_INT8_WEIGHTS)", backend.session)):
            variants[f"{pose} {label}"] = (lambda image, b, sess=sess, crops_of=crops_of, name=name: np.concatenate(
                [sess.run(None, {name: c[None]})[0] for c in crops_of(image, b)]), "per crop")
    reid = plugins.create("reid", "reid_onnx", models_dir=args.models_dir, num_threads=1)
    model = onnx.load(str(reid.model_path))
    for value in (*model.graph.input, *model.graph.output):
        value.type.tensor_type.shape.dim[0].dim_param = "batch"
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = 1, 1
    batched = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])

    def reid_blob(image, b):
        h, w = reid.input_hw
        crops = crop_boxes(image, b, (w, h)).astype(np.float32)[..., ::-1]
        return np.ascontiguousarray(((crops - reid.mean) / reid.std).transpose(0, 3, 1, 2))

    variants["re-ID one crop per call (as run)"] = (lambda image, b: plugins.run_batched(
        reid.session, reid_blob(image, b)), "per crop")
    variants["re-ID all crops of a frame in one call (symbolic batch)"] = (lambda image, b: batched.run(
        None, {"data": reid_blob(image, b)})[0], "per frame")
    cpu_ms = {name: [] for name in variants}
    outputs = {name: [] for name in variants}
    for image, b in zip(images, boxes):
        if not len(b):
            continue
        for name, (fn, _) in variants.items():
            t0 = time.process_time()
            outputs[name].append(fn(image, b))
            cpu_ms[name].append((time.process_time() - t0) * 1e3 / len(b))
    people = sum(len(b) for b in boxes)
    print(f"\nCPU ms per person (median over {len(cpu_ms[next(iter(cpu_ms))])} frames of {len(videos)} videos, "
          f"{people} people; crops made inside the timing), 1 onnxruntime thread; the variants in turn per frame; "
          "largest difference: to the first variant of the same model\n")
    print("| model and session | calls | CPU ms per person | largest output difference |")
    print("|---|---|---|---|")
    names = list(variants)
    for name in names:
        ref = next(n for n in names if n.split(" ")[0] == name.split(" ")[0])
        diff = max(float(np.abs(a - b).max()) for a, b in zip(outputs[name], outputs[ref]))
        print(f"| {name} | {variants[name][1]} | {np.median(cpu_ms[name]):.1f} | {diff:.1e} |")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", type=Path, required=True)
    p.add_argument("--videos", type=Path, required=True, help="folder of videos (one per camera)")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per video (default: 30 per step, every frame with --ray-workers)")
    p.add_argument("--ray-workers", type=int, nargs="+", default=None,
                   help="time the whole stage: local engine, then Ray with these worker counts")
    p.add_argument("--runs", type=int, default=3, help="with --ray-workers: runs per setting")
    p.add_argument("--chunk-frames", type=int, default=25, help="with --ray-workers: frames per chunk")
    p.add_argument("--skip-local", action="store_true", help="with --ray-workers: no local-engine row")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (the machine has 2 cores)")
    p.add_argument("--reid", default="reid_onnx")
    p.add_argument("--pose", default="movenet")
    p.add_argument("--compare-poses", nargs="+", default=None, metavar="POSE",
                   help="frames per CPU-second of these pose backends in turn (ratio: the last to the first)")
    p.add_argument("--before", action="store_true",
                   help="with --compare-poses: also each backend on a plain onnxruntime session")
    p.add_argument("--local", nargs="+", default=None, metavar="POSE",
                   help="time the whole stage on the local engine with these pose backends in turn")
    p.add_argument("--local-settings", nargs="+", choices=sorted(LOCAL_SETTINGS), default=["default"],
                   help="with --local: default (one worker thread per core) and/or old (1 worker, all cores)")
    p.add_argument("--sessions", action="store_true",
                   help="CPU ms per session call: plain vs folded pose sessions, re-ID per crop vs batched")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import cv2

    videos = sorted(v for v in args.videos.iterdir() if v.suffix.lower() in (".mp4", ".avi", ".mov", ".mkv"))
    if args.ray_workers:
        return bench_engines(args, videos)
    if args.local:
        return bench_local(args, videos)
    args.frames = args.frames or 30
    if args.compare_poses:
        return bench_poses(args, videos)
    if args.sessions:
        return bench_sessions(args, videos)
    cv2.setNumThreads(args.threads)
    conf = {**default_conf, "models_dir": args.models_dir, "reid": args.reid, "pose": args.pose}
    models = Models(conf, num_threads=args.threads)
    steps = ("decode", "detect", "pose", "reid")
    rows = []
    for video in videos:
        t = bench_video(video, models, args.frames)
        info = open_media(video).info()
        med = {s: float(np.median(t[s])) for s in steps}
        total = sum(med.values())
        rows.append((video.stem, f"{info.width}x{info.height}", len(t["decode"]), np.mean(t["people"]),
                     *[1 / med[s] for s in steps], 1 / total))
    print(f"\nfps = 1 / median seconds per frame; {args.threads} onnxruntime/OpenCV threads; "
          f"pose {args.pose}, re-ID {args.reid}\n")
    print("| camera | size | frames | people/frame | decode | detect | pose | re-ID | all steps |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]:.1f} | " + " | ".join(f"{v:.1f}" for v in r[4:]) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
