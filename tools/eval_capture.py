#!/usr/bin/env python
"""Phones, not a lab: time offsets between unsynchronised cameras, measured (issue #12).

    .venv/bin/python tools/eval_capture.py -o /tmp/capture                       # every part
    .venv/bin/python tools/eval_capture.py -o /tmp/capture --parts synthetic
    .venv/bin/python tools/eval_capture.py -o /tmp/capture --parts pose2sim --pose2sim-scene DIR

Parts (each prints markdown tables):
- synthetic: the ``default`` preset at 30 fps, 300 frames, every camera but cam0 offset by up to
  +-3 s (sub-frame parts included). Runs: ``--sync FILE`` with the true offsets (the synchronised
  run), ``--sync auto``, ``--sync none``. Offsets against the truth; cameras against the GT and the
  synchronised run (largest rotation difference after a similarity alignment).
- pose2sim: Pose2Sim's 4 synchronised real videos, detected (``pme-sfm detect``, ../shared/models),
  then cut at the poses level: cam02, cam03 and cam04 lose their first 7, 13 and 21 frames (their
  frames renumbered from 0, so their true offsets are +7, +13, +21). Runs: uncut ``none`` (the
  reference), uncut ``auto``, cut ``auto``; cameras against the uncut run and the Qualisys calibration.
- intrinsics: cameras.json without params (``--intrinsics unknown``) on the synthetic ``default``
  scene and on pose2sim (against the known-intrinsics runs and the calibrations), and the synthetic
  offsets scene with intrinsics withheld too (``--sync auto --intrinsics unknown``).
- synchronised: every real scene in ../shared that has time (Shelf: 301 frames; pose2sim above;
  pizza and Panoptic are single instants / 2 frames and must fall back to none): ``auto`` against
  ``none``.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

logger = logging.getLogger("eval_capture")
REPO = Path(__file__).resolve().parents[1]
SYNTH_OFFSETS_S = [0.0, 1.37, -2.05, 2.9, -0.6]
CUTS = {"cam02": 7, "cam03": 13, "cam04": 21}


def shared_dir() -> Path:
    return Path(os.environ.get("PME_SFM_SHARED") or REPO.parent / "shared")


def run(scene: Path, out: Path, sync: str, intrinsics: str = "known") -> dict:
    """pme-sfm run with --sync ``sync`` --intrinsics ``intrinsics``; returns timings and the reports."""
    from pme_sfm import pipeline

    t0 = time.perf_counter()
    pipeline.main(scene, out, {"overwrite": True, "sync": {"sync": sync}, "overlays": False,
                               "intrinsics": {"mode": intrinsics}})
    total = time.perf_counter() - t0
    report = json.loads((out / "report.json").read_text())
    matching = json.loads((out / "matching.json").read_text())
    sync_report = json.loads((out / "sync.json").read_text()) if (out / "sync.json").is_file() else None
    return {"total_s": total, "match_s": matching["timing"]["total_s"],
            "reconstruct_s": sum(report["timings_s"].values()), "intrinsics": report.get("intrinsics"),
            "sync_s": sync_report["timing_s"] if sync_report else 0.0, "sync": sync_report,
            "registered": report["cameras_registered"]}


def camera_diff(out: Path, ref_out: Path) -> dict:
    """Largest rotation / relative position difference between two runs' cameras (similarity-aligned)."""
    from pme_sfm.evaluation.ground_truth import read_cam_from_world
    from pme_sfm.evaluation.metrics import camera_errors

    est, ref = read_cam_from_world(out), read_cam_from_world(ref_out)
    if len(set(est) & set(ref)) < 3:
        return {"rotation_deg_max": float("nan"), "position_rel_max": float("nan")}
    e = camera_errors(est, ref, align="similarity")
    return {"rotation_deg_max": e["rotation_deg_max"], "position_rel_max": e["position_rel_max"]}


def gt_errors(scene: Path, out: Path) -> dict:
    from pme_sfm.evaluation.ground_truth import read_cam_from_world
    from pme_sfm.evaluation.metrics import camera_errors
    from pme_sfm.scene import read_gt

    gt = read_gt(scene)
    e = camera_errors(read_cam_from_world(out), gt.cam_from_world, align="similarity")
    return {"rotation_deg_max": e["rotation_deg_max"], "position_rel_max": e["position_rel_max"]}


def offsets_table(truth: dict, runs: dict[str, dict]) -> str:
    lines = ["| camera | true offset (frames) | " + " | ".join(
        f"{name}: integer | {name}: sub-frame | {name}: error | {name}: confidence" for name in runs) + " |",
        "|---" * (2 + 4 * len(runs)) + "|"]
    for cam, t in truth.items():
        row = [cam, f"{t:+.2f}"]
        for r in runs.values():
            c = r["sync"]["cameras"][cam]
            row += [f"{c['offset_frames_integer']:+d}", f"{c['offset_frames']:+.3f}",
                    f"{c['offset_frames'] - t:+.3f}", f"{c['confidence']:.2f}"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def runs_table(rows: dict[str, dict]) -> str:
    keys = ["registered", "rotation_deg_max (GT)", "position_rel_max (GT)", "rotation_deg_max (vs reference run)",
            "position_rel_max (vs reference run)", "sync_s", "match_s", "reconstruct_s"]
    lines = ["| run | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for name, r in rows.items():
        vals = []
        for k in keys:
            v = r.get(k, "-")
            vals.append(f"{v:.3f}" if isinstance(v, float) else str(v))
        lines.append(f"| {name} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def row(scene: Path, out: Path, res: dict, ref_out: Path | None, n_cams: int) -> dict:
    r = {"registered": f"{len(res['registered'])}/{n_cams}", "sync_s": res["sync_s"], "match_s": res["match_s"],
         "reconstruct_s": res["reconstruct_s"]}
    g = gt_errors(scene, out)
    r["rotation_deg_max (GT)"], r["position_rel_max (GT)"] = g["rotation_deg_max"], g["position_rel_max"]
    if ref_out is not None and ref_out != out:
        d = camera_diff(out, ref_out)
        r["rotation_deg_max (vs reference run)"] = d["rotation_deg_max"]
        r["position_rel_max (vs reference run)"] = d["position_rel_max"]
    return r


# ----------------------------------------------------------------------------- parts

def part_synthetic(work: Path) -> str:
    from pme_sfm.scene import read_gt
    from pme_sfm.synth.synthesize import main as synthesize

    scene = synthesize(work / "scene", preset="default",
                       overrides={"num_frames": 300, "fps": 30.0, "camera_time_offsets_s": SYNTH_OFFSETS_S})
    truth = read_gt(scene).info["time"]["offset_frames"]
    gt_file = work / "true_offsets.json"
    gt_file.write_text(json.dumps(truth))
    runs = {"true offsets (FILE)": run(scene, work / "file", str(gt_file)),
            "auto": run(scene, work / "auto", "auto"),
            "none": run(scene, work / "none", "none")}
    outs = {"true offsets (FILE)": work / "file", "auto": work / "auto", "none": work / "none"}
    rows = {k: row(scene, outs[k], runs[k], outs["true offsets (FILE)"], len(truth)) for k in runs}
    return ("**Synthetic `default`, 5 cameras, 300 frames at 30 fps, offsets up to +-3 s**\n\n"
            + offsets_table(truth, {"auto": runs["auto"]}) + "\n\n" + runs_table(rows) + "\n")


def cut_scene(scene_dir: Path, out: Path, cuts: dict[str, int]) -> Path:
    """A copy of a scene whose cameras lose their first frames (renumbered from 0); media not copied."""
    from pme_sfm.scene import load_scene, write_scene, read_gt

    scene = load_scene(scene_dir)
    poses = {}
    for cam, frames in scene.poses.items():
        k = cuts.get(cam, 0)
        poses[cam] = {f - k: pf for f, pf in frames.items() if f >= k}
    write_scene(out, scene.cameras, poses, read_gt(scene_dir), overwrite=True)
    from pme_sfm.synchronize import camera_fps
    from pme_sfm.synth.timing import write_camera_fps

    write_camera_fps(out / "cameras.json", camera_fps(scene_dir, scene.cameras, 30.0))  # the videos' rates
    return out


def detected_pose2sim(work: Path, scene: Path | None) -> Path:
    if scene is not None:
        return scene
    from pme_sfm.detect import detect_people
    from pme_sfm.datasets.convert import main as convert

    scene = work / "scene"
    if not (scene / "poses").is_dir():
        convert("pose2sim", shared_dir() / "data" / "pose2sim_single", scene, {"media": "symlink"}, overwrite=True)
        detect_people.main(scene, {"models_dir": str(shared_dir() / "models"), "overwrite": True,
                                   "progress": False})
    return scene


def part_pose2sim(work: Path, scene: Path | None) -> str:
    scene = detected_pose2sim(work, scene)
    cut = cut_scene(scene, work / "cut_scene", CUTS)
    outs = {"uncut, none": work / "uncut_none", "uncut, auto": work / "uncut_auto",
            "cut 7/13/21, auto": work / "cut_auto", "cut 7/13/21, none": work / "cut_none"}
    scenes = {"uncut, none": scene, "uncut, auto": scene, "cut 7/13/21, auto": cut, "cut 7/13/21, none": cut}
    syncs = {"uncut, none": "none", "uncut, auto": "auto", "cut 7/13/21, auto": "auto", "cut 7/13/21, none": "none"}
    runs = {k: run(scenes[k], outs[k], syncs[k]) for k in outs}
    rows = {k: row(scenes[k], outs[k], runs[k], outs["uncut, none"], 4) for k in outs}
    truth_cut = {"cam01": 0.0, **{c: float(v) for c, v in CUTS.items()}}
    truth_uncut = {c: 0.0 for c in truth_cut}
    return ("**Pose2Sim, 4 real videos (60 fps, 100 frames), detected; cut at the poses level**\n\n"
            + offsets_table(truth_cut, {"cut, auto": runs["cut 7/13/21, auto"]}) + "\n\n"
            + offsets_table(truth_uncut, {"uncut, auto": runs["uncut, auto"]}) + "\n\n" + runs_table(rows) + "\n")


def part_synchronised(work: Path) -> str:
    """Shelf, pizza, Panoptic: auto against none."""
    from pme_sfm.datasets.convert import main as convert

    data = shared_dir() / "data"
    lines = []
    scenes = {}
    if (data / "shelf").is_dir():
        scenes["shelf"] = convert("shelf", data / "shelf", work / "shelf" / "scene", {}, overwrite=True)
    if (data / "panoptic").is_dir():
        scenes["panoptic"] = convert("panoptic", data / "panoptic" / "160906_band1", work / "panoptic" / "scene",
                                     {}, overwrite=True)
    if (data / "panoptic_pizza").is_dir():
        from pme_sfm.detect import detect_people

        pizza = work / "pizza" / "scene"
        if not (pizza / "poses").is_dir():
            convert("pizza", data / "panoptic_pizza", pizza, {}, overwrite=True)
            detect_people.main(pizza, {"models_dir": str(shared_dir() / "models"), "overwrite": True,
                                       "progress": False})
        scenes["pizza"] = pizza
    rows = {}
    methods = {}
    for name, scene in scenes.items():
        n = len(json.loads((Path(scene) / "cameras.json").read_text())["cameras"])
        try:
            none = run(Path(scene), work / name / "none", "none")
            auto = run(Path(scene), work / name / "auto", "auto")
        except Exception as e:  # a scene that cannot reconstruct at all: say so in the table
            lines.append(f"- {name}: {type(e).__name__}: {e}")
            continue
        rows[f"{name}, none"] = row(Path(scene), work / name / "none", none, None, n)
        rows[f"{name}, auto"] = row(Path(scene), work / name / "auto", auto, work / name / "none", n)
        methods[name] = (auto["sync"]["method"],
                         {c: e["offset_frames"] for c, e in auto["sync"]["cameras"].items()})
    text = "**Synchronised real scenes: auto against none**\n\n" + runs_table(rows) + "\n\n"
    text += "\n".join(f"- {name}: method `{m}`, offsets {o}" for name, (m, o) in methods.items())
    return text + "\n" + "\n".join(lines) + "\n"


def withheld(scene: Path, out: Path) -> Path:
    """A view of ``scene`` whose cameras.json keeps model, width, height (and fps) but no params."""
    cams = json.loads((Path(scene) / "cameras.json").read_text())["cameras"]
    out.mkdir(parents=True, exist_ok=True)
    (out / "cameras.json").write_text(json.dumps(
        {"cameras": {n: {k: v for k, v in c.items() if k != "params"} for n, c in cams.items()}}))
    for sub in ("poses", "gt"):
        if (out / sub).is_symlink():
            (out / sub).unlink()
        os.symlink(Path(scene, sub).resolve(), out / sub)
    return out


def focal_table(scene: Path, runs: dict[str, dict]) -> str:
    cams = json.loads((Path(scene) / "cameras.json").read_text())["cameras"]
    lines = ["| run | camera | true focal | initial | estimated | error | standard error (probe) |",
             "|---|---|---|---|---|---|---|"]
    for name, r in runs.items():
        for cam, e in r["intrinsics"]["cameras"].items():
            f_true = cams[cam]["params"][0]
            f0, f1 = e["initial_params"][0], e["estimated_params"][0]
            std = e.get("sensitivity", {}).get("focal_std_rel", float("nan"))
            lines.append(f"| {name} | {cam} | {f_true:.1f} | {f0:.1f} | {f1:.1f} | {100 * (f1 / f_true - 1):+.2f}% | "
                         f"{100 * std:.2f}% |")
    return "\n".join(lines)


def part_intrinsics(work: Path, pose2sim_scene: Path | None) -> str:
    """Intrinsics withheld: synthetic default, pose2sim, and synthetic with offsets + withheld."""
    from pme_sfm.synth.synthesize import main as synthesize

    text = []
    scene = synthesize(work / "synthetic" / "scene", preset="default")
    wh = withheld(scene, work / "synthetic" / "withheld")
    runs = {"known": run(scene, work / "synthetic" / "known", "none"),
            "unknown": run(wh, work / "synthetic" / "unknown", "none", "unknown")}
    rows = {k: row(scene, work / "synthetic" / k, runs[k], work / "synthetic" / "known", 5) for k in runs}
    text.append("**Synthetic `default` (200 frames), intrinsics withheld**\n\n" + runs_table(rows) + "\n\n"
                + focal_table(scene, {"unknown": runs["unknown"]}) + "\n")
    p2s = detected_pose2sim(work / "pose2sim", pose2sim_scene)
    wh = withheld(p2s, work / "pose2sim" / "withheld")
    runs = {"known": run(p2s, work / "pose2sim" / "known", "none"),
            "unknown": run(wh, work / "pose2sim" / "unknown", "none", "unknown")}
    rows = {k: row(p2s, work / "pose2sim" / k, runs[k], work / "pose2sim" / "known", 4) for k in runs}
    text.append("**Pose2Sim, intrinsics withheld (compared with the Qualisys calibration)**\n\n"
                + runs_table(rows) + "\n\n" + focal_table(p2s, {"unknown": runs["unknown"]}) + "\n")
    both = synthesize(work / "both" / "scene", preset="default",
                      overrides={"num_frames": 300, "fps": 30.0, "camera_time_offsets_s": SYNTH_OFFSETS_S})
    wh = withheld(both, work / "both" / "withheld")
    runs = {"auto + unknown": run(wh, work / "both" / "auto_unknown", "auto", "unknown")}
    rows = {k: row(both, work / "both" / "auto_unknown", runs[k], None, 5) for k in runs}
    truth = json.loads((both / "gt" / "info.json").read_text())["time"]["offset_frames"]
    text.append("**Synthetic `default`, offsets up to +-3 s and intrinsics withheld, both at once**\n\n"
                + runs_table(rows) + "\n\n" + offsets_table(truth, {"auto": runs["auto + unknown"]}) + "\n\n"
                + focal_table(both, runs) + "\n")
    return "\n".join(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--parts", default="synthetic,pose2sim,synchronised,intrinsics")
    p.add_argument("--pose2sim-scene", type=Path, default=None,
                   help="an already detected pose2sim scene folder (else converted and detected here)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname).1s %(name)s: %(message)s")
    import pme_sfm  # noqa: F401  (before pycolmap: see pme_sfm/__init__.py, zlib)
    try:
        import pycolmap
        pycolmap.logging.minloglevel = 2
    except Exception:
        pass
    parts = args.parts.split(",")
    out = []
    if "synthetic" in parts:
        out.append(part_synthetic(args.output / "synthetic"))
    if "pose2sim" in parts:
        out.append(part_pose2sim(args.output / "pose2sim", args.pose2sim_scene))
    if "synchronised" in parts:
        out.append(part_synchronised(args.output / "synchronised"))
    if "intrinsics" in parts:
        out.append(part_intrinsics(args.output / "intrinsics", args.pose2sim_scene))
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
