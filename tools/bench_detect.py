"""Throughput of the `detect` stage per step (decode, detect, pose, re-ID) on real videos.

Prints a markdown table of frames per second (1 / median seconds per frame) per camera.

    .venv/bin/python tools/bench_detect.py --models-dir ../shared/models \
        --videos ../shared/data/pose2sim_single/videos --frames 30 --threads 2
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from pme_sfm.detect_people import Models, default_conf  # noqa: E402
from pme_sfm.media import open_media  # noqa: E402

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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models-dir", type=Path, required=True)
    p.add_argument("--videos", type=Path, required=True, help="folder of videos (one per camera)")
    p.add_argument("--frames", type=int, default=30, help="frames per video")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads (the machine has 2 cores)")
    p.add_argument("--reid", default="reid_onnx")
    p.add_argument("--pose", default="movenet")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    import cv2

    cv2.setNumThreads(args.threads)
    conf = {**default_conf, "models_dir": args.models_dir, "reid": args.reid, "pose": args.pose}
    models = Models(conf, num_threads=args.threads)
    videos = sorted(v for v in args.videos.iterdir() if v.suffix.lower() in (".mp4", ".avi", ".mov", ".mkv"))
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
