#!/usr/bin/env python
"""Scale: where time and memory go as the problem grows. Prints markdown tables (docs/scale.md).

    .venv/bin/python tools/bench_scale.py frames --frames 300,3000,30000 --repeats 3,3,1
    .venv/bin/python tools/bench_scale.py frames --frames 300,3000,30000 --identities gt --work W --reuse
    .venv/bin/python tools/bench_scale.py subset --frames 200,1000 --max-mapping-frames none,500,200

``frames``: synthetic `default` scenes (5 cameras, 3 people) of each length. Every stage runs in a
child process of its own, so its peak memory (the largest resident size, VmHWM) is its own: the
synthesis, matching (once per length, or the scene's ground-truth identities with ``--identities
gt``), and ``reconstruct`` ``--repeats`` times (medians; its report.json gives the seconds, CPU
seconds and peak memory of each step, COLMAP's mapper child included). Camera errors against the
ground truth next to the times, and the largest change of a relative camera rotation against the
run on the reference length (``--reference``, 3000 frames; or its output left in ``--work`` by an
earlier run), so that speed never hides a loss.

``subset``: the mapper on every frame or on an evenly spread subset (``max_mapping_frames``).

``cameras``: the real CMU Panoptic HD dome (``../shared/data/panoptic/160906_band1``, 31 cameras, its 3 GT people
at 2 instants projected into the cameras, ``--dome-noise-px`` of pixel noise), N of its HD cameras spread around
the dome; ``people``: synthetic `default` with P people and ``--people-frames`` frames, the area grown with the
crowd. Both run ``pme-sfm run`` end to end in a child process (``--config`` passed on), medians over
``--repeats``, camera errors against the ground truth.

    .venv/bin/python tools/bench_scale.py cameras --values 5,15,31 --repeats 3
    .venv/bin/python tools/bench_scale.py people --values 4,20 --repeats 3

``clustering`` (tools/bench_clustering.py): one frame's clustering at 31 cameras, this checkout and other
checkouts' trees in turn (``git archive COMMIT | tar -x -C DIR``):

    .venv/bin/python tools/bench_scale.py clustering --code DIR --repeats 3
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_clustering  # noqa: E402  (the clustering grid, a module of its own)
from pme_sfm.evaluation.camera_metrics import relative_rotation_change_deg  # noqa: E402

# ----------------------------------------------------------------------------- child processes

CHILD = """
import json, sys, time
import pme_sfm
from pme_sfm.usage import cpu_seconds, peak_memory_mb
t0 = time.perf_counter()
result = {STAGE}
print(json.dumps({"s": time.perf_counter() - t0, "cpu_s": cpu_seconds(), "peak_mb": peak_memory_mb(),
                  "result": result}))
"""
STAGES = {
    "synth": "str(__import__('pme_sfm.synth.synthesize', fromlist=['main']).main(sys.argv[1], "
             "overrides=json.loads(sys.argv[2])))",
    "match": "str(__import__('pme_sfm.matching.match_people', fromlist=['main']).main(sys.argv[1], sys.argv[2], "
             "json.loads(sys.argv[3])))",
    "reconstruct": "str(__import__('pme_sfm.reconstruction.reconstruct', fromlist=['main']).main(sys.argv[1], "
                   "sys.argv[2], sys.argv[3], json.loads(sys.argv[4])))",
}


def run_child(stage: str, *args: str) -> dict:
    """One stage in a fresh Python: {"s", "cpu_s", "peak_mb", "result"}."""
    proc = subprocess.run([sys.executable, "-c", CHILD.replace("{STAGE}", STAGES[stage]), *args],
                          capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"{stage} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- frames grid

def bench_length(work: Path, frames: int, identities: str, repeats: int, reuse: bool = False) -> dict:
    """Synthesis (unless ``reuse`` and ``work`` has the scene), matching and ``repeats``
    reconstructions of one recording length."""
    from pme_sfm.evaluation.ground_truth import evaluate, read_cam_from_world

    scene = work / f"scene{frames}"
    row = {"frames": frames, "synth": None}
    if not (reuse and (scene / "gt" / "identities.jsonl").is_file()):
        row["synth"] = run_child("synth", str(scene), json.dumps({"num_frames": frames, "seed": 0}))
    if identities == "gt":
        ids, row["match"] = scene / "gt" / "identities.jsonl", None
    else:
        row["match"] = run_child("match", str(scene), str(work / f"ids{frames}"), json.dumps({"overwrite": True}))
        ids = work / f"ids{frames}" / "identities.jsonl"
    out = work / f"out{frames}"
    runs = []
    for _ in range(repeats):
        run = run_child("reconstruct", str(scene), str(ids), str(out), json.dumps({"overwrite": True}))
        run["report"] = report = json.loads((out / "report.json").read_text())
        mappers = report["mapper_runs"]  # forkserver children: not in the process's own usage
        run["cpu_s"] += sum(m["cpu_s"] for m in mappers)
        run["peak_mb"] = max([run["peak_mb"]] + [m["peak_memory_mb"] for m in mappers])
        runs.append(run)
    row["runs"], row["figures"], row["poses"] = runs, evaluate(scene, out), read_cam_from_world(out)
    return row


def _median(values) -> float:
    return statistics.median(values)


STEP_GROUPS = (  # table column: report.json steps (reading_s is the report's own key)
    ("reading", ("reading_s",)),
    ("pairs + database", ("correspondences_s", "two_view_geometry_s", "database_s")),
    ("mapping", ("mapping_s",)),
    ("BA", ("bundle_adjustment_s",)),
    ("final BA", ("final_bundle_adjustment_s",)),
    ("triangulation", ("triangulation_s",)),
    ("clean-up", ("skeleton_cleanup_s",)),
    ("scale", ("scale_s",)),
    ("export", ("export_s",)),
)


def _step_seconds(report: dict, steps) -> float:
    table = {"reading_s": report["reading_s"], **report["timings_s"]}
    return sum(table.get(s, 0.0) for s in steps)  # reports before the final BA have no final_bundle_adjustment_s


def frames_table(rows: list[dict], reference: int, reference_poses: dict | None) -> str:
    """Two tables: seconds per stage (medians; CPU seconds of the whole reconstruct next to its
    wall time) with accuracy, and the peak memory after each stage."""
    head = ["frames", "synth s", "match s"] + [f"{g} s" for g, _ in STEP_GROUPS] + \
        ["reconstruct s", "reconstruct CPU s", "peak MB", "mapping frames", "rotation_deg_max",
         f"rotation change vs {reference} deg", "mpjpe_mm"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        runs, fig = r["runs"], r["figures"]
        cells = [f"{r['frames']}", "reused" if r["synth"] is None else f"{r['synth']['s']:.1f}",
                 "gt ids" if r["match"] is None else f"{r['match']['s']:.1f}"]
        cells += [f"{_median(_step_seconds(x['report'], steps) for x in runs):.1f}" for _, steps in STEP_GROUPS]
        subset = runs[0]["report"]["mapping_frames"]["frames"]
        change = relative_rotation_change_deg(r["poses"], reference_poses) if reference_poses else float("nan")
        cells += [f"{_median(x['s'] for x in runs):.1f}", f"{_median(x['cpu_s'] for x in runs):.1f}",
                  f"{max(x['peak_mb'] for x in runs):.0f}", "all" if subset is None else str(len(subset)),
                  f"{fig['rotation_deg_max']:.3f}", f"{change:.4f}", f"{fig['mpjpe_mm']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    mem_head = ["frames", "synth", "match"] + [g for g, _ in STEP_GROUPS[:-1]] + ["export (whole run)"]
    lines += ["", "Peak memory (MB, the process's largest resident size up to the end of each stage):", "",
              "| " + " | ".join(mem_head) + " |", "|" + "---|" * len(mem_head)]
    steps_mem = [("reading",)] + [tuple(s.removesuffix("_s") + "_s" for s in steps) for _, steps in STEP_GROUPS[1:-1]]
    for r in rows:
        rep = r["runs"][0]["report"]["peak_memory_mb"]
        cells = [str(r["frames"]), "-" if r["synth"] is None else f"{r['synth']['peak_mb']:.0f}",
                 "-" if r["match"] is None else f"{r['match']['peak_mb']:.0f}"]
        cells += [f"{max(rep.get(s, 0.0) for s in steps):.0f}" for steps in steps_mem]
        cells.append(f"{max(x['peak_mb'] for x in r['runs']):.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def frames_main(args) -> int:
    work = args.work or Path(tempfile.mkdtemp(prefix="pme-scale-"))
    rows = []
    lengths = [int(f) for f in args.frames.split(",")]
    repeats = [int(r) for r in args.repeats.split(",")]
    for frames, repeat in zip(lengths, repeats * len(lengths) if len(repeats) == 1 else repeats):
        tic = time.perf_counter()
        rows.append(bench_length(work, frames, args.identities, repeat, args.reuse))
        print(f"<!-- {frames} frames done in {time.perf_counter() - tic:.0f} s ({work}) -->", flush=True)
    ref = next((r["poses"] for r in rows if r["frames"] == args.reference), None)
    if ref is None and (work / f"out{args.reference}" / "sparse" / "0").is_dir():  # an earlier run in --work
        from pme_sfm.evaluation.ground_truth import read_cam_from_world

        ref = read_cam_from_world(work / f"out{args.reference}")
    print(frames_table(rows, args.reference, ref))
    (work / "frames.json").write_text(json.dumps(
        [{k: v for k, v in r.items() if k != "poses"} for r in rows], indent=1, default=float))
    return 0


# ----------------------------------------------------------------------------- subset grid

RECONSTRUCT = """
import json, resource, sys, time
from pme_sfm.reconstruction import reconstruct
t0 = time.perf_counter()
reconstruct.main(sys.argv[1], sys.argv[2], sys.argv[3], {**json.loads(sys.argv[4]), "overwrite": True})
print(json.dumps({"s": time.perf_counter() - t0, "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def subset_main(args) -> int:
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


def axes_main(args) -> int:
    """``cameras``: the real Panoptic HD dome with N of its cameras; ``people``: synthetic crowds of P people."""
    work = args.work or Path(tempfile.mkdtemp(prefix="pme-scale-"))
    values = [int(v) for v in args.values.split(",")]
    if args.grid == "cameras":
        print_rows("cameras", values, lambda c: dome_scene(work, c, args.dome_noise_px), args.config, args.repeats)
    else:
        print_rows("people", values, lambda p: crowd_scene(work, p, args.people_frames), args.config, args.repeats)
    return 0


# ----------------------------------------------------------------------------- CLI

def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="grid", required=True)
    frames = sub.add_parser("frames", help="recording length: time and memory per stage")
    frames.add_argument("--frames", default="300,3000,30000", help="comma-separated recording lengths")
    frames.add_argument("--identities", choices=("match", "gt"), default="match",
                        help="match: run `match` once per length; gt: the scene's ground-truth identities")
    frames.add_argument("--repeats", default="1", help="reconstruct runs per length (medians): one number, "
                        "or one per length")
    frames.add_argument("--reference", type=int, default=3000, help="length the cameras are compared with")
    frames.add_argument("--work", type=Path, default=None, help="keep the scenes and outputs here")
    frames.add_argument("--reuse", action="store_true",
                        help="use the scenes already in --work (scene<frames>/, as this tool writes them)")
    subset = sub.add_parser("subset", help="the mapper on every frame or on an evenly spread subset")
    subset.add_argument("--frames", default="200,1000", help="comma-separated recording lengths")
    subset.add_argument("--max-mapping-frames", default="none,500,200",
                        help="comma-separated values of max_mapping_frames (none = every frame)")
    subset.add_argument("--repeats", type=int, default=1, help="runs per setting (the median is shown)")
    subset.add_argument("--work", type=Path, default=None, help="keep the scenes and outputs here")
    for axis, default, what in (("cameras", "5,15,31", "numbers of Panoptic HD cameras"),
                                ("people", "4,20,200", "numbers of people per frame")):
        axis_parser = sub.add_parser(axis, help=f"`pme-sfm run` end to end for several {what}")
        axis_parser.add_argument("--values", default=default, help=f"comma-separated {what}")
        axis_parser.add_argument("--repeats", type=int, default=1, help="runs per setting (the median is shown)")
        axis_parser.add_argument("--work", type=Path, default=None, help="keep the scenes and outputs here")
        axis_parser.add_argument("--config", type=Path, default=None, help="stage options for every `pme-sfm run`")
        axis_parser.add_argument("--dome-noise-px", type=float, default=2.0, help="pixel noise of the dome's joints")
        axis_parser.add_argument("--people-frames", type=int, default=50, help="frames of the people scenes")
    bench_clustering.add_arguments(sub.add_parser("clustering", help="one frame's clustering at many cameras, "
                                                  "per code checkout (tools/bench_clustering.py)"))
    args = parser.parse_args()
    return {"frames": frames_main, "subset": subset_main, "cameras": axes_main, "people": axes_main,
            "clustering": bench_clustering.clustering_main}[args.grid](args)


if __name__ == "__main__":
    sys.exit(main())
