#!/usr/bin/env python
"""Scale: the cost and accuracy of pme_sfm as the recording, the cameras and the people grow.
Prints one markdown table per axis asked for.

    .venv/bin/python tools/bench_scale.py --frames 200,1000 --max-mapping-frames none,500,200
    .venv/bin/python tools/bench_scale.py --frames 3000 --repeats 3
    .venv/bin/python tools/bench_scale.py --frames none --cameras 5,15,31 --people 4,20,200 --repeats 3

Frames: synthetic `default` scenes (5 cameras, 3 people); matching runs once per length (its time
is shown too) and each reconstruction reuses its identities; peak memory is the largest resident
size of the reconstruction's process (ru_maxrss).
Cameras: the real CMU Panoptic HD dome (``../shared/data/panoptic/160906_band1``, 31 cameras, its
3 GT people at 2 instants projected into the cameras, ``--dome-noise-px`` of pixel noise),
5 / 15 / 31 of its HD cameras spread around the dome; ``pme-sfm run`` end to end in a child
process (start-up included). People: synthetic `default` with P people and ``--people-frames``
frames, the area grown with the crowd (side max(6, 1.5 sqrt(P)) m, cameras as far out in
proportion), ``pme-sfm run`` end to end. ``--config FILE.json`` is passed to every ``pme-sfm run``.
Times are medians over ``--repeats``. Camera errors against the scene's ground truth, so speed
never hides a loss.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RECONSTRUCT = """
import json, resource, sys, time
from pme_sfm.reconstruction import reconstruct
t0 = time.perf_counter()
reconstruct.main(sys.argv[1], sys.argv[2], sys.argv[3], {**json.loads(sys.argv[4]), "overwrite": True})
print(json.dumps({"s": time.perf_counter() - t0, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""
RUN = """
import json, resource, sys, time
t0 = time.perf_counter()
from pme_sfm import cli
rc = cli.main(sys.argv[1:])
peak = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
print(json.dumps({"rc": rc, "s": time.perf_counter() - t0, "peak_mb": peak / 1024}))
"""
SHARED = Path(os.environ.get("PME_SFM_SHARED") or Path(__file__).resolve().parents[2] / "shared")


def run_pipeline(scene: Path, out: Path, config: Path | None, repeats: int) -> dict:
    """``pme-sfm run SCENE -o OUT`` ``repeats`` times in a child; the medians and the last run's figures."""
    from pme_sfm.evaluation.ground_truth import evaluate

    argv = ["-q", "run", str(scene), "-o", str(out), "--overwrite"] + (["--config", str(config)] if config else [])
    runs = []
    for _ in range(repeats):
        done = subprocess.run([sys.executable, "-c", RUN, *argv], capture_output=True, text=True)
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]) if done.stdout.strip() else {"rc": -1})
        if runs[-1]["rc"] != 0:
            return {"failed": (done.stderr.strip().splitlines() or ["?"])[-1][:120]}
    match = json.loads((out / "matching.json").read_text())
    fig = evaluate(scene, out)
    return {"s": statistics.median(r["s"] for r in runs), "peak_mb": max(r["peak_mb"] for r in runs),
            "match_s": match["timing"]["total_s"], "matched": match["counts"]["matched"],
            "detections": match["counts"]["detections"], **fig}


def print_rows(axis: str, values: list[int], make_scene, config: Path | None, repeats: int) -> None:
    print(f"\n| {axis} | detections | matched | run s (median) | match s | reconstruct s | peak MB | registered | "
          "rotation_deg_max | position_rel_max | mpjpe_mm |\n|---|---|---|---|---|---|---|---|---|---|---|")
    for value in values:
        scene, out = make_scene(value)
        r = run_pipeline(scene, out, config, repeats)
        if "failed" in r:
            print(f"| {value} | - | - | failed: {r['failed']} | | | | | | | |", flush=True)
            continue
        print(f"| {value} | {r['detections']} | {r['matched']} | {r['s']:.1f} | {r['match_s']:.1f} | "
              f"{r['reconstruct_s']:.1f} | {r['peak_mb']:.0f} | {r['registered']} | {r['rotation_deg_max']:.4f} | "
              f"{r['position_rel_max']:.2%} | {r['mpjpe_mm']:.1f} |", flush=True)


def dome_scene(work: Path, num_cameras: int, noise_px: float) -> tuple[Path, Path]:
    from pme_sfm.datasets import convert

    scene = work / f"dome{num_cameras}"
    convert.main("panoptic", SHARED / "data" / "panoptic" / "160906_band1", scene,
                 {"num_cameras": num_cameras, "noise_px": noise_px, "seed": 0}, overwrite=True)
    return scene, work / f"dome{num_cameras}_out"


def crowd_scene(work: Path, num_people: int, frames: int) -> tuple[Path, Path]:
    from pme_sfm.synth.synthesize import main as synthesize

    side = max(6.0, 1.5 * math.sqrt(num_people))
    scene = synthesize(work / f"crowd{num_people}", overrides={
        "num_frames": frames, "seed": 0, "num_people": num_people, "area_size_m": [side, side],
        "camera_distance_m": [4.5 * side / 6, 8.0 * side / 6]})
    return Path(scene), work / f"crowd{num_people}_out"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", default="200,1000", help="comma-separated recording lengths (none = skip)")
    parser.add_argument("--max-mapping-frames", default="none,500,200",
                        help="comma-separated values of max_mapping_frames (none = every frame)")
    parser.add_argument("--repeats", type=int, default=1, help="runs per setting (the median is shown)")
    parser.add_argument("--work", type=Path, default=None, help="keep the scenes and outputs here")
    parser.add_argument("--cameras", default=None, help="comma-separated numbers of Panoptic HD cameras (5,15,31)")
    parser.add_argument("--dome-noise-px", type=float, default=2.0, help="pixel noise of the dome's 2D joints")
    parser.add_argument("--people", default=None, help="comma-separated numbers of people per frame (4,20,200)")
    parser.add_argument("--people-frames", type=int, default=50, help="frames of the people scenes")
    parser.add_argument("--config", type=Path, default=None, help="stage options passed to every `pme-sfm run`")
    args = parser.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="pme-scale-"))
    if args.cameras:
        print_rows("cameras", [int(v) for v in args.cameras.split(",")],
                   lambda c: dome_scene(work, c, args.dome_noise_px), args.config, args.repeats)
    if args.people:
        print_rows("people", [int(v) for v in args.people.split(",")],
                   lambda p: crowd_scene(work, p, args.people_frames), args.config, args.repeats)
    if args.frames != "none":
        frames_table(args, work)
    return 0


def frames_table(args, work: Path) -> None:
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.matching import match_people
    from pme_sfm.synth.synthesize import main as synthesize

    print("| frames | max_mapping_frames | match s | reconstruct s (median) | mapping s | peak MB | points3D | "
          "rotation_deg_max | mpjpe_mm |\n|---|---|---|---|---|---|---|---|---|")
    for frames in map(int, args.frames.split(",")):
        scene = synthesize(work / f"scene{frames}", overrides={"num_frames": frames, "seed": 0})
        t0 = time.perf_counter()
        ids = match_people.main(scene, work / f"ids{frames}", {"overwrite": True})
        match_s = time.perf_counter() - t0
        for value in args.max_mapping_frames.split(","):
            limit = None if value == "none" else int(value)
            out = work / f"out{frames}_{value}"
            runs = [json.loads(subprocess.run(
                [sys.executable, "-c", RECONSTRUCT, str(scene), str(ids), str(out),
                 json.dumps({"max_mapping_frames": limit})], check=True, capture_output=True, text=True
            ).stdout.strip().splitlines()[-1]) for _ in range(args.repeats)]
            report = json.loads((out / "report.json").read_text())
            fig = evaluate(scene, out)
            print(f"| {frames} | {value} | {match_s:.1f} | {statistics.median(r['s'] for r in runs):.1f} | "
                  f"{report['timings_s']['mapping_s']:.1f} | {max(r['peak_mb'] for r in runs):.0f} | "
                  f"{report['num_points3D']} | {fig['rotation_deg_max']:.3f} | {fig['mpjpe_mm']:.1f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
