"""``bench_scale.py clustering``: one frame's clustering at many cameras, per code checkout (docs/scale.md).

Each code (this checkout, or the folder of another checkout's tree given with ``--code``, e.g. from
``git archive COMMIT | tar -x -C DIR``) runs in a child Python with that tree first on its path:
1. once, ``match_scene`` on the scene with its defaults, recording the inputs of every call of
   ``cluster_frame`` and ``epipolar_pair_cost`` (each code with its own pair geometries);
2. ``--repeats`` times, the codes in turn: every recorded call timed again with one BLAS thread.

Per frame (the median over the frames of a run; then the median of the runs):
- appearance clustering: ``cluster_frame`` without a pair cost (the appearance round);
- geometry round, clustering: ``cluster_frame`` with the pair cost (every geometry round's calls);
- geometry round, epipolar costs + clustering: the same calls with ``epipolar_pair_cost`` before, called as
  that code's ``match_scene`` calls it: code that normalises the joints once for all rounds
  (``frames.cost_keypoints``) gets them, and each frame is charged a frame's share of that normalisation
  (once per round, although the pipeline does it once per recording).
Wall milliseconds (``time.perf_counter``) and, steadier on a shared machine, CPU milliseconds
(``time.process_time``) of the process.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

RECORD = """
import pickle, sys
import pme_sfm
from pme_sfm.matching import match_people as mp
from pme_sfm.scene import load_scene
calls, geometries = [], []
cluster_frame, epipolar_pair_cost = mp.cluster_frame, mp.epipolar_pair_cost
def record_cluster(samples, k, conf, pair_cost=None):
    calls.append((samples, k, conf, pair_cost is not None and len(geometries) - 1))
    return cluster_frame(samples, k, conf, pair_cost=pair_cost)
def record_epipolar(scene, samples, geo, conf, *rest):  # rest: the joints normalised once (newer code)
    if not geometries or geometries[-1] is not geo:
        geometries.append(geo)
    return epipolar_pair_cost(scene, samples, geo, conf, *rest)
mp.cluster_frame, mp.epipolar_pair_cost = record_cluster, record_epipolar
scene = load_scene(sys.argv[1])
mp.match_scene(scene, mp.merge_conf({}), progress=False)
with open(sys.argv[2], "wb") as f:
    pickle.dump({"scene": scene, "calls": calls, "geometries": geometries}, f)
"""

TIME = """
import inspect, json, pickle, statistics, sys, time
import pme_sfm
from threadpoolctl import threadpool_limits
from pme_sfm.matching import match_people as mp
with open(sys.argv[1], "rb") as f:
    rec = pickle.load(f)
scene, out = rec["scene"], {"appearance": [], "geometry_clustering": [], "geometry_round": []}
cpu = {key: [] for key in out}
with threadpool_limits(1, user_api="blas"):
    # Newer code normalises the joints once for every round (frames.cost_keypoints) and passes them in, as
    # match_scene does; each frame of a round is charged a whole frame's share of that normalisation.
    rest, norm_wall, norm_cpu = (), 0.0, 0.0
    if "keypoints" in inspect.signature(mp.epipolar_pair_cost).parameters:
        from pme_sfm.matching.frames import cost_keypoints
        w0, c0 = time.perf_counter(), time.process_time()
        rest = (cost_keypoints(scene),)
        n = len(scene.frames)
        norm_wall, norm_cpu = (time.perf_counter() - w0) / n, (time.process_time() - c0) / n
    for samples, k, conf, geo in rec["calls"]:
        w0, c0 = time.perf_counter(), time.process_time()
        if geo is False:
            mp.cluster_frame(samples, k, conf)
            out["appearance"].append(time.perf_counter() - w0)
            cpu["appearance"].append(time.process_time() - c0)
            continue
        pc = mp.epipolar_pair_cost(scene, samples, rec["geometries"][geo], conf, *rest)
        w1, c1 = time.perf_counter(), time.process_time()
        mp.cluster_frame(samples, k, conf, pair_cost=pc)
        w2, c2 = time.perf_counter(), time.process_time()
        out["geometry_clustering"].append(w2 - w1)
        cpu["geometry_clustering"].append(c2 - c1)
        out["geometry_round"].append(w2 - w0 + norm_wall)
        cpu["geometry_round"].append(c2 - c0 + norm_cpu)
print(json.dumps({"wall_ms": {k: 1e3 * statistics.median(v) for k, v in out.items() if v},
                  "cpu_ms": {k: 1e3 * statistics.median(v) for k, v in cpu.items() if v},
                  "frames": {k: len(v) for k, v in out.items()}, "num_geometries": [len(g) for g in rec["geometries"]]}))
"""

MEASURES = (("appearance", "appearance clustering"),
            ("geometry_clustering", "geometry round: clustering with the pair cost"),
            ("geometry_round", "geometry round: epipolar costs + clustering"))


def _child(code: Path | None, work: Path, script: str, *args: str) -> str:
    """A fresh Python with ``code`` (a checkout's tree) first on its path, run in ``work`` so that the
    current directory does not shadow it."""
    env = dict(os.environ)
    if code is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(code)] + [p for p in [env.get("PYTHONPATH")] if p])
    proc = subprocess.run([sys.executable, "-c", script, *args], cwd=work, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"clustering bench child ({code or 'this checkout'}) failed: {proc.stderr[-2000:]}")
    return proc.stdout


def scene_for(args, work: Path) -> Path:
    if args.scene is not None:
        return args.scene
    scene = work / f"synth_{args.cameras}cams_{args.frames}frames"
    if not (scene / "cameras.json").is_file():
        from pme_sfm.synth.synthesize import main as synthesize

        synthesize(scene, overrides={"num_cameras": args.cameras, "num_frames": args.frames, "seed": 0})
    return scene


def clustering_main(args) -> int:
    import tempfile

    work = (args.work or Path(tempfile.mkdtemp(prefix="pme-clustering-"))).resolve()
    work.mkdir(parents=True, exist_ok=True)
    scene = scene_for(args, work).resolve()
    codes = [("this checkout", None)] + [(str(c), c.resolve()) for c in args.code]
    inputs = {}
    for i, (label, code) in enumerate(codes):
        inputs[label] = work / f"inputs_{i}.pkl"
        if not (args.reuse and inputs[label].is_file()):
            _child(code, work, RECORD, str(scene), str(inputs[label]))
        print(f"<!-- inputs of {label} recorded -->", flush=True)
    runs = {label: [] for label, _ in codes}
    for _ in range(args.repeats):  # the codes in turn
        for label, code in codes:
            runs[label].append(json.loads(_child(code, work, TIME, str(inputs[label])).strip().splitlines()[-1]))
    print(clustering_table(codes, runs, scene))
    return 0


def clustering_table(codes: list, runs: dict, scene: Path) -> str:
    head = ["per frame"] + [f"{label}: {unit} ms (runs) | median" for label, _ in codes for unit in ("wall", "CPU")]
    lines = [f"Scene {scene.name}; frames timed: {runs[codes[0][0]][0]['frames']}; pair geometries per round: "
             + "; ".join(f"{label} {runs[label][0]['num_geometries']}" for label, _ in codes), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * (1 + 4 * len(codes))]
    for key, name in MEASURES:
        cells = [name]
        for label, _ in codes:
            for unit in ("wall_ms", "cpu_ms"):
                values = [r[unit].get(key, float("nan")) for r in runs[label]]
                cells += [" / ".join(f"{v:.1f}" for v in values), f"{statistics.median(values):.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if len(codes) > 1:
        lines += ["", "Ratios of the medians (other code / this checkout), wall and CPU:"]
        for key, name in MEASURES:
            ratios = []
            for label, _ in codes[1:]:
                for unit in ("wall_ms", "cpu_ms"):
                    mine = statistics.median(r[unit].get(key, float("nan")) for r in runs[codes[0][0]])
                    theirs = statistics.median(r[unit].get(key, float("nan")) for r in runs[label])
                    ratios.append(f"{label} {unit[:-3]} {theirs / mine:.1f}x")
            lines.append(f"- {name}: " + ", ".join(ratios))
    return "\n".join(lines)


def add_arguments(parser) -> None:
    parser.add_argument("--scene", type=Path, default=None,
                        help="scene folder with re-ID features (default: synthetic, --cameras x --frames)")
    parser.add_argument("--cameras", type=int, default=31, help="cameras of the synthetic scene")
    parser.add_argument("--frames", type=int, default=30, help="frames of the synthetic scene")
    parser.add_argument("--code", type=Path, action="append", default=[],
                        help="another checkout's tree to time in turn with this one (repeatable)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per code (the median is shown)")
    parser.add_argument("--work", type=Path, default=None, help="keep the scene and recorded inputs here")
    parser.add_argument("--reuse", action="store_true", help="use the inputs recorded in --work before")


def main() -> int:
    """The same as ``bench_scale.py clustering``."""
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return clustering_main(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
