#!/usr/bin/env python
"""End to end: the wall time of `pme-sfm run` on a scene, where it goes, and the accuracy beside it.

    .venv/bin/python tools/bench_run.py SCENE -o OUT [--runs 3] [--set STAGE.KEY=VALUE ...]
    .venv/bin/python tools/bench_run.py SCENE -o OUT --compare OTHER_CHECKOUT   # alternating runs

Each run is a fresh `pme-sfm -q run SCENE -o OUT/<this|other>_<i> --overwrite` process (start-up and
imports count, as a user waits for them), timed from outside. Per run the table gives the wall time,
the CPU seconds of the process, its children and the mapper's runs, the stage times the outputs record (matching.json
``timing.total_s``; report.json ``timings_s``: mapping, bundle adjustment, the rest), and, when
SCENE/gt has cameras, the figures of ``pme_sfm.evaluation.ground_truth.evaluate`` (largest camera
rotation error, PCP on Shelf-style GT, MPJPE on COCO-17 GT). ``--compare`` runs OTHER_CHECKOUT's own
``.venv/bin/pme-sfm`` in turn with this checkout's, so a shared, noisy machine loads both alike; the
last rows are the medians and their ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

def one_run(pme_sfm: Path, scene: Path, out: Path, set_items: list[str]) -> dict:
    """One `pme-sfm run` in a fresh process: wall and CPU seconds and the stage times it recorded."""
    cmd = [str(pme_sfm), "-q", "run", str(scene), "-o", str(out), "--overwrite"]
    for item in set_items:
        cmd += ["--set", item]
    before = os.times()
    t0 = time.perf_counter()
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    after = os.times()
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    report = json.loads((out / "report.json").read_text())
    matching = json.loads((out / "matching.json").read_text())
    stages = report.get("timings_s", {})
    reconstruct_s = sum(stages.values()) + report.get("reading_s", 0.0)
    # the mapper runs in a forkserver's child, which the OS does not count as ours: report.json does
    mapper_cpu_s = sum(r.get("cpu_s", 0.0) for r in report.get("mapper_runs", []))
    return {"wall_s": wall,
            "cpu_s": (after.children_user - before.children_user) + (after.children_system - before.children_system)
            + mapper_cpu_s,
            "match_s": float(matching.get("timing", {}).get("total_s", float("nan"))),
            "reconstruct_s": reconstruct_s, "mapping_s": stages.get("mapping_s", float("nan")),
            "bundle_adjustment_s": stages.get("bundle_adjustment_s", float("nan")),
            "mapper_runs": len(report.get("mapper_runs", []))}


def accuracy(scene: Path, out: Path) -> dict:
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.scene import read_gt

    gt = read_gt(scene)
    if gt is None or not gt.cam_from_world:
        return {}
    res = evaluate(scene, out)
    keep = ("registered", "rotation_deg_max", "pcp", "pcp_voxelpose_head", "mpjpe_mm")
    return {k: round(res[k], 3) if isinstance(res[k], float) else res[k] for k in keep if k in res}


COLUMNS = ("wall_s", "cpu_s", "match_s", "reconstruct_s", "mapping_s", "bundle_adjustment_s", "mapper_runs")


def _row(name: str, run: dict, figures: dict) -> str:
    cells = [f"{run[c]:.2f}" if isinstance(run[c], float) else str(run[c]) for c in COLUMNS]
    return "| " + " | ".join([name] + cells + [str(figures.get(k, "-")) for k in FIGURE_COLUMNS]) + " |"


FIGURE_COLUMNS = ("registered", "rotation_deg_max", "pcp", "pcp_voxelpose_head", "mpjpe_mm")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("scene", type=Path)
    ap.add_argument("-o", "--output", type=Path, required=True, help="folder for the runs' outputs")
    ap.add_argument("--runs", type=int, default=3, help="runs per checkout (default 3)")
    ap.add_argument("--compare", type=Path, default=None,
                    help="another checkout (with its .venv) run in turn with this one")
    ap.add_argument("--set", dest="set_items", action="append", default=[], metavar="STAGE.KEY=VALUE",
                    help="options of `pme-sfm run` for every run")
    args = ap.parse_args(argv)
    # this checkout's pme-sfm is the one beside the Python running this tool (its venv)
    checkouts = {"this": Path(sys.executable).parent / "pme-sfm"}
    if args.compare:
        checkouts["other"] = args.compare.resolve() / ".venv" / "bin" / "pme-sfm"
    runs: dict[str, list[dict]] = {name: [] for name in checkouts}
    figures: dict[str, list[dict]] = {name: [] for name in checkouts}
    for i in range(args.runs):
        for name, checkout in checkouts.items():
            out = args.output / f"{name}_{i}"
            runs[name].append(one_run(checkout, args.scene, out, args.set_items))
            figures[name].append(accuracy(args.scene, out))
    print("| run | " + " | ".join(COLUMNS + FIGURE_COLUMNS) + " |")
    print("|" + "---|" * (1 + len(COLUMNS) + len(FIGURE_COLUMNS)))
    medians = {}
    for name in checkouts:
        for i, (run, fig) in enumerate(zip(runs[name], figures[name])):
            print(_row(f"{name} {i + 1}", run, fig))
        medians[name] = {c: float(statistics.median(r[c] for r in runs[name])) for c in COLUMNS}
        print(_row(f"{name} median", medians[name], figures[name][-1]))
    if args.compare:
        ratio = {c: medians["other"][c] / medians["this"][c] if medians["this"][c] else float("nan")
                 for c in COLUMNS}
        print(_row("other / this", ratio, {}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
