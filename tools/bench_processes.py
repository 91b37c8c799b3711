#!/usr/bin/env python
"""`pme-sfm run` on one scene with 1, 2, ... worker processes (``match.processes``, ``reconstruct.processes``),
the settings in turn (so that they share the machine's load), and a markdown table: wall, CPU seconds of
the whole process tree, the tree's peak memory, the load average, the stage timers, and whether each
setting's identities.jsonl, cameras.toml and skeletons.jsonl are byte for byte those of the first.

    .venv/bin/python tools/bench_processes.py W/scene3000 -o W/bench_processes --processes 1,2 --repeats 3

Memory: the process tree's proportional set size (PSS: a page shared by the forked workers counts once
in all), sampled every ``--sample-s``; "report_peak_mb" is report.json's: the pme-sfm process's own
largest RSS (VmHWM) up to the scale step.
CPU: user + system of pme-sfm and every child it waited for (its workers; the mapper's children are
the forkserver's: report.json's cpu_s has them, and they are the same work whatever the setting).
"""
from __future__ import annotations

import argparse
import filecmp
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

COMPARED = ("identities.jsonl", "cameras.toml", "skeletons.jsonl")


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            todo += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            pass
    return out


def _pss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def run_once(scene: Path, out: Path, processes: int, sample_s: float) -> dict:
    argv = [str(Path(sys.executable).parent / "pme-sfm"), "-q", "run", str(scene), "-o", str(out), "--overwrite",
            "--set", f"match.processes={processes}", "--set", f"reconstruct.processes={processes}"]
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    peak_pss = 0.0
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        peak_pss = max(peak_pss, sum(_pss_mb(p) for p in _tree(proc.pid)))
        time.sleep(sample_s)
    wall = time.perf_counter() - t0
    err = proc.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(argv)} failed: {err.strip().splitlines()[-1:]}")
    match = json.loads((out / "matching.json").read_text())["timing"]
    report = json.loads((out / "report.json").read_text())
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_pss_mb": peak_pss,
            "report_peak_mb": max(report["peak_memory_mb"].values()), "load": (load + os.getloadavg()[0]) / 2,
            "reading_s": report.get("reading_s", 0.0), "tracking_s": match["tracking_s"],
            "clustering_s": match["clustering_s"], "geometry_s": match["geometry_s"],
            "match_s": match["total_s"], "triangulation_s": report["timings_s"]["triangulation_s"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", type=Path)
    parser.add_argument("-o", "--output", type=Path, required=True, help="folder for the runs' outputs")
    parser.add_argument("--processes", default="1,2", help="comma-separated worker counts")
    parser.add_argument("--repeats", type=int, default=3, help="runs per setting (medians)")
    parser.add_argument("--sample-s", type=float, default=1.0, help="memory sampling interval")
    args = parser.parse_args()
    settings = [int(v) for v in args.processes.split(",")]
    runs: dict[int, list[dict]] = {n: [] for n in settings}
    for _ in range(args.repeats):
        for n in settings:  # in turn: the settings share the machine's load
            runs[n].append(run_once(args.scene, args.output / f"p{n}", n, args.sample_s))
            print(f"processes {n}: " + ", ".join(f"{k} {v:.1f}" for k, v in runs[n][-1].items()),
                  file=sys.stderr, flush=True)
    keys = ["wall_s", "cpu_s", "peak_pss_mb", "report_peak_mb", "load", "tracking_s", "clustering_s", "geometry_s",
            "match_s", "triangulation_s"]
    print(f"\n{args.scene}, medians of {args.repeats} run(s) each, in turn\n")
    print("| processes | " + " | ".join(keys) + " | wall vs first | same outputs as first |")
    print("|---" * (len(keys) + 3) + "|")
    first = statistics.median(r["wall_s"] for r in runs[settings[0]])
    for n in settings:
        med = {k: statistics.median(r[k] for r in runs[n]) for k in keys}
        same = all(filecmp.cmp(args.output / f"p{settings[0]}" / f, args.output / f"p{n}" / f, shallow=False)
                   for f in COMPARED)
        print(f"| {n} | " + " | ".join(f"{med[k]:.1f}" for k in keys) + f" | {med['wall_s'] / first:.2f} | "
              f"{'yes' if same else 'NO'} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
