#!/usr/bin/env python
"""How to tell cameras that share no person: the two-view inlier ratio of the matched joints and the
rigidity of the reconstructed people (median coefficient of variation of bone lengths over time),
for camera pairs that see the same people and pairs of cameras taken from different synthetic
scenes. Prints markdown tables.

    .venv/bin/python tools/eval_pair_support.py                          # 8 unrelated pairs
    .venv/bin/python tools/eval_pair_support.py --runs OUT1 OUT2 ...     # + real runs' matching.json

The inlier ratio is ``matching.json["pair_support"]`` (essential-matrix RANSAC at 9 px on the joints
the same id holds in both cameras); matching leaves a camera unmatched when its best pair is below
``min_pair_inlier_ratio``.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path


def unrelated_pairs(work: Path, count: int) -> list[tuple[str, float, int, float]]:
    from pme_sfm import pipeline
    from pme_sfm.errors import StageError
    from pme_sfm.synth.synthesize import main as synthesize

    rows = []
    for s in range(count):
        people_a, people_b = 1 + s % 3, 1 + (s + 1) % 3
        a = synthesize(work / f"a{s}", overrides={"num_cameras": 2, "num_people": people_a, "num_frames": 60,
                                                   "seed": 100 + s})
        b = synthesize(work / f"b{s}", overrides={"num_cameras": 2, "num_people": people_b, "num_frames": 60,
                                                   "seed": 200 + s})
        scene = work / f"s{s}"
        shutil.copytree(a / "poses" / "cam0", scene / "poses" / "cam0")
        shutil.copytree(b / "poses" / "cam1", scene / "poses" / "cam1")
        cams = {"cam0": json.loads((a / "cameras.json").read_text())["cameras"]["cam0"],
                "cam1": json.loads((b / "cameras.json").read_text())["cameras"]["cam1"]}
        (scene / "cameras.json").write_text(json.dumps({"cameras": cams}))
        out = work / f"out{s}"
        checks_off = {"overlays": False, "match": {"min_pair_inlier_ratio": 0.0},  # measure, do not refuse
                      "reconstruct": {"min_inlier_ratio": 0.0, "max_bone_length_cv": None}}
        try:
            pipeline.main(scene, out, checks_off)
            cv = json.loads((out / "report.json").read_text())["skeletons"]["bone_length_cv"]
        except StageError:
            cv = float("nan")  # nothing reconstructed
        matching = json.loads((out / "matching.json").read_text())
        rows.append((f"{people_a} vs {people_b} people (seeds {100 + s}, {200 + s})",
                     matching["pair_support"].get("cam0-cam1", float("nan")), matching["counts"]["matched"], cv))
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=8, help="unrelated camera pairs to make")
    parser.add_argument("--runs", type=Path, nargs="*", default=[], help="output folders of pme-sfm run")
    args = parser.parse_args()
    import pycolmap

    pycolmap.logging.minloglevel = 2  # COLMAP's INFO lines would bury the tables
    work = Path(tempfile.mkdtemp(prefix="pme-pairs-"))
    try:
        print("Cameras with no person in common (synthetic, 60 frames):\n")
        print("| pair | inlier ratio | detections matched | bone length CV |\n|---|---|---|---|")
        for name, ratio, matched, cv in unrelated_pairs(work, args.count):
            print(f"| {name} | {ratio:.3f} | {matched} | {cv:.3f} |")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.runs:
        print("\nCamera pairs of real runs (the same people):\n")
        print("| run | pairs | lowest ratio | highest | lowest best per camera | bone length CV |\n"
              "|---|---|---|---|---|---|")
        for out in args.runs:
            support = json.loads((out / "matching.json").read_text()).get("pair_support", {})
            report = out / "report.json"
            cv = json.loads(report.read_text())["skeletons"].get("bone_length_cv") if report.is_file() else None
            cv = "-" if cv is None else f"{cv:.3f}"
            if not support:
                print(f"| {out} | 0 | - | - | - | {cv} |")
                continue
            cams = {c for pair in support for c in pair.split("-")}
            best = min(max(r for p, r in support.items() if c in p.split("-")) for c in cams)
            print(f"| {out} | {len(support)} | {min(support.values()):.3f} | {max(support.values()):.3f} | "
                  f"{best:.3f} | {cv} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
