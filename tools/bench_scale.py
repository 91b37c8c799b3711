#!/usr/bin/env python
"""Long recordings: the cost and accuracy of `reconstruct` as the recording grows, with the mapper
on every frame or on an evenly spread subset (``max_mapping_frames``). Prints a markdown table.

    .venv/bin/python tools/bench_scale.py --frames 200,1000 --max-mapping-frames none,500,200
    .venv/bin/python tools/bench_scale.py --frames 3000 --repeats 3

Synthetic `default` scenes (5 cameras, 3 people); matching runs once per length (its time is shown
too) and each reconstruction reuses its identities. Times are medians over ``--repeats``; peak
memory is the largest resident size of the reconstruction's process (ru_maxrss). Camera errors
against the scene's ground truth, so speed never hides a loss.
"""
from __future__ import annotations

import argparse
import json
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", default="200,1000", help="comma-separated recording lengths")
    parser.add_argument("--max-mapping-frames", default="none,500,200",
                        help="comma-separated values of max_mapping_frames (none = every frame)")
    parser.add_argument("--repeats", type=int, default=1, help="runs per setting (the median is shown)")
    parser.add_argument("--work", type=Path, default=None, help="keep the scenes and outputs here")
    args = parser.parse_args()
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.matching import match_people
    from pme_sfm.synth.synthesize import main as synthesize

    work = args.work or Path(tempfile.mkdtemp(prefix="pme-scale-"))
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
