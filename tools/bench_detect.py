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

With ``--compare-poses A B ...`` it runs detect + pose + re-ID with each pose backend in turn on every
decoded frame (one onnxruntime thread) and prints frames per CPU-second of this process (1 / median
CPU seconds per frame): on a machine shared with other jobs the wall time says more about them than
about the models, the CPU time much less, and the backends alternate frame by frame:

    .venv/bin/python tools/bench_detect.py --models-dir ../shared/models \
        --videos ../shared/data/pose2sim_single/videos --frames 20 --compare-poses movenet movenet_thunder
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
    """Keeps the Ray engine's per-run figures (wall time, the workers' CPU-seconds)."""

    def __init__(self):
        super().__init__()
        self.stats: list[dict] = []

    def emit(self, record):
        if hasattr(record, "ray_stats"):
            self.stats.append(record.ray_stats)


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
    runs = [] if args.skip_local else [("local", "default (1 process, %d threads)" % (os.cpu_count() or 1), {})]
    runs += [("ray", f"{n} worker(s) x 1 thread", {"engine": "ray", "ray_workers": n, "threads": 1,
                                                    "chunk_frames": args.chunk_frames})
             for n in args.ray_workers]
    ray.init(address="local", num_cpus=max(args.ray_workers), include_dashboard=False,
             logging_level=logging.WARNING, object_store_memory=256 * 2**20)
    rows = []
    load = [os.getloadavg()[0]]
    handler = StatsHandler()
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


def bench_poses(args, videos: list[Path]) -> int:
    """Frames per CPU-second of detect + pose + re-ID per pose backend, the backends alternating per frame."""
    models = {pose: Models({**default_conf, "models_dir": args.models_dir, "reid": args.reid, "pose": pose},
                           num_threads=1) for pose in args.compare_poses}
    print(f"\nframes per CPU-second (1 / median CPU seconds per frame of detect + pose + re-ID; decoding "
          f"not counted), 1 onnxruntime thread, re-ID {args.reid}, {args.frames} frames per camera\n")
    print("| camera | people/frame | " + " | ".join(args.compare_poses) + " | ratio |")
    print("|---|---|" + "---|" * (len(models) + 1))
    for video in videos:
        cpu_s = {pose: [] for pose in models}
        people = []
        for frame, image in open_media(video).frames(max_frames=args.frames):
            for pose, m in models.items():
                t0 = time.process_time()
                people.append(len(m.people(video.stem, frame, image)))
                cpu_s[pose].append(time.process_time() - t0)
        fps = [1 / float(np.median(cpu_s[pose])) for pose in models]
        print(f"| {video.stem} | {np.mean(people):.1f} | " + " | ".join(f"{v:.1f}" for v in fps)
              + f" | {fps[-1] / fps[0]:.2f} |")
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
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import cv2

    videos = sorted(v for v in args.videos.iterdir() if v.suffix.lower() in (".mp4", ".avi", ".mov", ".mkv"))
    if args.ray_workers:
        return bench_engines(args, videos)
    args.frames = args.frames or 30
    if args.compare_poses:
        return bench_poses(args, videos)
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
