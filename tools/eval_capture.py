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
  reference), uncut ``auto``, uncut with cam03 moved by -1 frame (FILE), the uncut frames 21-99 only,
  cut ``auto`` / ``none`` / the true offsets (FILE) / cam03 at 12; cameras against the uncut run and
  the Qualisys calibration. Then ``auto`` on windows of the uncut recording, and each camera pair's
  offset from the Qualisys calibration alone (epipolar distances against offset).
- intrinsics: cameras.json without params (``--intrinsics unknown``) on the synthetic ``default``
  scene and on pose2sim (against the known-intrinsics runs and the calibrations); on the synthetic
  scene also ``unknown`` with fx and fy estimated apart (``square_pixels`` off, the earlier method),
  ``refine`` from focal lengths 20% long with the true principal point, and how much the pass-1
  model's reprojection cost pins the principal point.
- both: the synthetic offsets scene with intrinsics withheld too (``--sync auto --intrinsics
  unknown``), with the true offsets (``--sync FILE --intrinsics unknown``), and ``auto`` with
  ``square_pixels`` off.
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
FXFY = "unknown, fx and fy apart (square_pixels off)"
REUSE = False  # --reuse: tables from the outputs of an earlier run of this tool (same -o), no new runs


def shared_dir() -> Path:
    return Path(os.environ.get("PME_SFM_SHARED") or REPO.parent / "shared")


def run(scene: Path, out: Path, sync: str, intrinsics: str = "known", intrinsics_options: dict | None = None) -> dict:
    """pme-sfm run with --sync ``sync`` --intrinsics ``intrinsics`` (and ``intrinsics_options``);
    returns timings and the reports."""
    from pme_sfm import pipeline

    t0 = time.perf_counter()
    if not (REUSE and (out / "report.json").is_file()):
        from pme_sfm.errors import ReconstructionError

        try:
            pipeline.main(scene, out, {"overwrite": True, "sync": {"sync": sync}, "overlays": False,
                                       "intrinsics": {"mode": intrinsics, **(intrinsics_options or {})}})
        except ReconstructionError as e:  # a run that refuses its model: say so in the table
            return {"error": str(e)}
    total = time.perf_counter() - t0
    report = json.loads((out / "report.json").read_text())
    matching = json.loads((out / "matching.json").read_text())
    sync_report = json.loads((out / "sync.json").read_text()) if (out / "sync.json").is_file() else None
    return {"total_s": total, "match_s": matching["timing"]["total_s"],
            "reconstruct_s": sum(report["timings_s"].values()), "intrinsics": report.get("intrinsics"),
            "sync_s": sync_report["timing_s"] if sync_report else 0.0, "sync": sync_report,
            "registered": report["cameras_registered"], "reprojection_px": report["mean_reprojection_error_px"]}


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
    est = read_cam_from_world(out)
    if len(set(est) & set(gt.cam_from_world)) < 3:  # too few to align
        return {"rotation_deg_max": float("nan"), "position_rel_max": float("nan")}
    e = camera_errors(est, gt.cam_from_world, align="similarity")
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
    keys = ["registered", "reprojection_px", "rotation_deg_max (GT)", "position_rel_max (GT)", "rotation_deg_max (vs reference run)",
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
    if "error" in res:
        return {"registered": f"failed: {res['error'][:90]}..."}
    r = {"registered": f"{len(res['registered'])}/{n_cams}", "reprojection_px": res["reprojection_px"],
         "sync_s": res["sync_s"], "match_s": res["match_s"],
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
    from pme_sfm.sync.synchronize import camera_fps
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


def _main_person(frames: dict) -> dict[int, np.ndarray]:
    """{frame: [17 x 3] (x, y, score)}: per frame the detection with the highest summed score."""
    out = {}
    for f, pf in frames.items():
        kps = np.asarray(pf.keypoints, float)
        if len(kps):
            out[f] = kps[int(np.argmax(kps[:, :, 2].sum(1)))]
    return out


def calibrated_offsets(scene_dir: Path, min_score: float = 0.5, max_offset: float = 3.0) -> str:
    """Each camera pair's time offset with the scene's calibration (gt/) and no sync algorithm: the
    main person's joints of camera A at frame g against camera B's at the fractional frame g + d
    (linear between frames), their distance to the calibration's epipolar lines (symmetric, px);
    median per offset d, and the d of the smallest median (parabola through its neighbours).
    d > 0: B's frame g + d shows the instant of A's frame g, i.e. B's offset (sync.json) minus A's is -d."""
    from pme_sfm.geometry import skew, symmetric_epipolar_px
    from pme_sfm.scene import load_scene, read_gt

    scene = load_scene(scene_dir)
    gt = read_gt(scene_dir).cam_from_world
    names = [n for n in scene.camera_names if n in gt]
    people = {n: _main_person(scene.poses[n]) for n in names}
    offsets = np.round(np.arange(-max_offset, max_offset + 0.01, 0.25), 2)
    whole = [o for o in offsets if o == int(o) and (o % 2 == 0 or max_offset <= 3)]
    lines = ["| pair A-B | " + " | ".join(f"d = {o:+g}" for o in whole) + " | smallest at d = |",
             "|---" * (2 + len(whole)) + "|"]
    for ia, a in enumerate(names):
        for b in names[ia + 1:]:
            Ra, ta = gt[a]
            Rb, tb = gt[b]
            R = Rb @ Ra.T
            E = skew(tb - R @ ta) @ R                   # xb^T E xa = 0, normalised coordinates
            fa, fb = (0.5 * (scene.cameras[n].K[0, 0] + scene.cameras[n].K[1, 1]) for n in (a, b))
            med = []
            for d in offsets:
                xa, xb = [], []
                for g, ka in people[a].items():
                    s = g + d
                    f0 = int(np.floor(s))
                    if f0 not in people[b] or f0 + 1 not in people[b]:
                        continue
                    al = s - f0
                    kb = (1 - al) * people[b][f0] + al * people[b][f0 + 1]
                    ok = (ka[:, 2] >= min_score) & (people[b][f0][:, 2] >= min_score) & \
                         (people[b][f0 + 1][:, 2] >= min_score)
                    xa.append(ka[ok, :2])
                    xb.append(kb[ok, :2])
                if not xa:
                    med.append(float("nan"))
                    continue
                na = scene.cameras[a].undistort_to_normalized(np.concatenate(xa))
                nb = scene.cameras[b].undistort_to_normalized(np.concatenate(xb))
                med.append(float(np.median(symmetric_epipolar_px(E, na, nb, fa, fb))))
            med = np.array(med)
            j = int(np.nanargmin(med))
            best = offsets[j]
            if 0 < j < len(med) - 1:
                y0, y1, y2 = med[j - 1:j + 2]
                den = y0 - 2 * y1 + y2
                if den > 0:
                    best = offsets[j] + 0.5 * (y0 - y2) / den * (offsets[1] - offsets[0])
            shown = [f"{m:.2f}" for o, m in zip(offsets, med) if o in whole]
            lines.append(f"| {a}-{b} | " + " | ".join(shown) + f" | {best:+.2f} |")
    return "\n".join(lines)


def offsets_file(path: Path, offsets: dict[str, float]) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(offsets))
    return str(path)


def window_offsets(scene_dir: Path, windows: list[tuple[int, int]]) -> str:
    """``--sync auto``'s offsets (timesync.estimate_offsets, default options) on frame windows of
    the scene: does a camera's offset stay put over the recording?"""
    from pme_sfm.sync import synchronize
    from pme_sfm.sync import timesync
    from pme_sfm.scene import load_scene

    scene = load_scene(scene_dir)
    fps = synchronize.camera_fps(scene_dir, scene.cameras, 30.0)
    lines = ["| frames | " + " | ".join(scene.camera_names) + " |", "|---" * (1 + len(scene.camera_names)) + "|"]
    for lo, hi in windows:
        poses = {c: {f: p for f, p in frames.items() if lo <= f < hi} for c, frames in scene.poses.items()}
        r = timesync.estimate_offsets(scene.cameras, poses, fps, {})
        lines.append(f"| {lo}-{hi - 1} | " + " | ".join(
            f"{r.offset_frames[c]:+.2f} ({r.confidence[c]:.2f})" for c in scene.camera_names) + " |")
    return "\n".join(lines)


def part_pose2sim(work: Path, scene: Path | None) -> str:
    scene = detected_pose2sim(work, scene)
    cut = cut_scene(scene, work / "cut_scene", CUTS)
    late = cut_scene(scene, work / "late_scene", {c: 21 for c in ("cam01", *CUTS)})
    true_file = offsets_file(work / "true_offsets.json", CUTS)
    cam03_file = offsets_file(work / "cam03_12.json", {**CUTS, "cam03": CUTS["cam03"] - 1})
    shift_file = offsets_file(work / "uncut_cam03_-1.json", {"cam03": -1})
    plan = {"uncut, none": (scene, "none"), "uncut, auto": (scene, "auto"),
            "uncut, FILE cam03 -1": (scene, shift_file), "uncut frames 21-99 only, none": (late, "none"),
            "cut 7/13/21, auto": (cut, "auto"), "cut 7/13/21, none": (cut, "none"),
            "cut 7/13/21, FILE 7/13/21": (cut, true_file), "cut 7/13/21, FILE 7/12/21": (cut, cam03_file)}
    outs = {k: work / k.replace(" ", "_").replace(",", "").replace("/", "-") for k in plan}
    runs = {k: run(plan[k][0], outs[k], plan[k][1]) for k in plan}
    rows = {k: row(plan[k][0], outs[k], runs[k], outs["uncut, none"], 4) for k in plan}
    truth_cut = {"cam01": 0.0, **{c: float(v) for c, v in CUTS.items()}}
    truth_uncut = {c: 0.0 for c in truth_cut}
    return ("**Pose2Sim, 4 real videos (60 fps, 100 frames), detected; cut at the poses level**\n\n"
            + offsets_table(truth_cut, {"cut, auto": runs["cut 7/13/21, auto"]}) + "\n\n"
            + offsets_table(truth_uncut, {"uncut, auto": runs["uncut, auto"]}) + "\n\n" + runs_table(rows) + "\n\n"
            + "Cameras of one run against another (largest rotation difference, deg, similarity-aligned):\n\n"
            + "\n".join(f"- {a} vs {b}: {camera_diff(outs[a], outs[b])['rotation_deg_max']:.3f}" for a, b in (
                ("cut 7/13/21, auto", "cut 7/13/21, FILE 7/13/21"), ("cut 7/13/21, FILE 7/12/21", "cut 7/13/21, FILE 7/13/21"),
                ("cut 7/13/21, FILE 7/13/21", "uncut frames 21-99 only, none"))) + "\n\n"
            + "Uncut, `auto` on windows of the recording (offset in frames, confidence):\n\n"
            + window_offsets(scene, [(0, 60), (40, 100), (0, 100)]) + "\n\n"
            + "Uncut, each camera pair's offset from the Qualisys calibration alone (median symmetric epipolar "
              "distance in px of the main person's joints, score >= 0.5, against the offset d of B):\n\n"
            + calibrated_offsets(scene) + "\n")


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


def withheld(scene: Path, out: Path, focal_factor: float | None = None) -> Path:
    """A view of ``scene`` whose cameras.json keeps model, width, height (and fps) but no params; or,
    with ``focal_factor``, the true params with the focal lengths times it (``--intrinsics refine``)."""
    cams = json.loads((Path(scene) / "cameras.json").read_text())["cameras"]
    out.mkdir(parents=True, exist_ok=True)
    if focal_factor is None:
        cams = {n: {k: v for k, v in c.items() if k != "params"} for n, c in cams.items()}
    else:
        cams = {n: {**c, "params": [v * focal_factor if i < 2 else v for i, v in enumerate(c["params"])]}
                for n, c in cams.items()}
    (out / "cameras.json").write_text(json.dumps({"cameras": cams}))
    for sub in ("poses", "gt"):
        if (out / sub).is_symlink():
            (out / sub).unlink()
        os.symlink(Path(scene, sub).resolve(), out / sub)
    return out


def focal_table(scene: Path, runs: dict[str, dict]) -> str:
    cams = json.loads((Path(scene) / "cameras.json").read_text())["cameras"]
    from pme_sfm.scene import Camera

    lines = ["| run | camera | true focal | initial | estimated | error | error (fy) | standard error (probe) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in runs.items():
        for cam, e in (r.get("intrinsics") or {"cameras": {}})["cameras"].items():
            true_K = Camera(cam, cams[cam]["model"], 1, 1, cams[cam]["params"]).K
            est_K = Camera(cam, e["model"], 1, 1, e["estimated_params"]).K
            f_true, f0, f1 = true_K[0, 0], e["initial_params"][0], est_K[0, 0]
            fy_error = est_K[1, 1] / true_K[1, 1] - 1
            std = e.get("sensitivity", {}).get("focal_std_rel", float("nan"))
            lines.append(f"| {name} | {cam} | {f_true:.1f} | {f0:.1f} | {f1:.1f} | {100 * (f1 / f_true - 1):+.2f}% | "
                         f"{100 * fy_error:+.2f}% | {100 * std:.2f}% |")
    for name, r in runs.items():
        if "error" in r:
            lines.append(f"\n- {name}: refused: {r['error']}")
            continue
        rigid = r["intrinsics"].get("rigidity") or {}
        lines.append(f"\n- {name}: all focals scaled together: standard error "
                     f"{100 * r['intrinsics'].get('focal_std_rel_common', float('nan')):.2f}%; rigidity scale "
                     f"x{rigid.get('scale', float('nan')):.4f}; warnings: {r['intrinsics'].get('warnings', [])}")
    return "\n".join(lines)


def principal_point_check(model_dir: Path, scene: Path) -> str:
    """How much the reprojection errors of a pass-1 model (intrinsics estimated, principal point at
    the image centre) pin the principal point: its cost (sum of squared reprojection errors, px^2)
    as it is, with the true intrinsics (poses and points re-adjusted), and with the principal point
    and distortion freed (pycolmap's BA); and the cameras' rotation errors in each."""
    import pycolmap

    truth = json.loads((Path(scene) / "cameras.json").read_text())["cameras"]
    from pme_sfm.reconstruction.intrinsics import _squared_error
    from pme_sfm.evaluation.metrics import camera_errors
    from pme_sfm.scene import read_gt

    gt = read_gt(scene).cam_from_world

    def adjust(rec, free: bool):
        from pme_sfm.reconstruction.mapping import bundle_adjust

        bundle_adjust(rec, max_num_iterations=200, refine_intrinsics=(free, free, free), constant_cameras=[])

    def measure(rec, name):
        from pme_sfm.geometry import image_cam_from_world

        poses = {im.name: image_cam_from_world(im) for im in rec.images.values() if im.has_pose}
        pp = max(float(np.hypot(rec.cameras[im.camera_id].params[2] - 0.5 - truth[im.name]["params"][2],
                                rec.cameras[im.camera_id].params[3] - 0.5 - truth[im.name]["params"][3]))
                 for im in rec.images.values())
        return (f"| {name} | {_squared_error(rec)[0]:.0f} | {pp:.1f} | "
                f"{camera_errors(poses, gt)['rotation_deg_max']:.3f} |")

    lines = ["| pass-1 model | cost (px^2) | largest principal point error (px) | rotation_deg_max (GT) |",
             "|---|---|---|---|"]
    rec = pycolmap.Reconstruction(str(model_dir))
    lines.append(measure(rec, "as estimated (principal point at the centre)"))
    adjust(rec, True)
    lines.append(measure(rec, "principal point, focal, distortion freed"))
    rec = pycolmap.Reconstruction(str(model_dir))
    for im in rec.images.values():
        params = np.array(truth[im.name]["params"], float)
        params[2:4] += 0.5  # COLMAP pixels
        rec.cameras[im.camera_id].params = params
    adjust(rec, False)
    lines.append(measure(rec, "true intrinsics"))
    return "\n".join(lines)


def part_intrinsics(work: Path, pose2sim_scene: Path | None) -> str:
    """Intrinsics withheld: synthetic default, pose2sim, and synthetic with offsets + withheld."""
    from pme_sfm.synth.synthesize import main as synthesize

    text = []
    scene = synthesize(work / "synthetic" / "scene", preset="default")
    wh = withheld(scene, work / "synthetic" / "withheld")
    off = withheld(scene, work / "synthetic" / "focal_off", focal_factor=1.2)
    runs = {"known": run(scene, work / "synthetic" / "known", "none"),
            "unknown": run(wh, work / "synthetic" / "unknown", "none", "unknown"),
            FXFY: run(wh, work / "synthetic" / "unknown_fxfy", "none", "unknown", {"square_pixels": False}),
            "refine from focal x1.2 (true principal point)": run(off, work / "synthetic" / "focal_off_refine",
                                                                 "none", "refine")}
    outs = {"known": "known", "unknown": "unknown", FXFY: "unknown_fxfy",
            "refine from focal x1.2 (true principal point)": "focal_off_refine"}
    rows = {k: row(scene, work / "synthetic" / outs[k], runs[k], work / "synthetic" / "known", 5) for k in runs}
    text.append("**Synthetic `default` (200 frames), intrinsics withheld**\n\n" + runs_table(rows) + "\n\n"
                + focal_table(scene, {k: runs[k] for k in runs if k != "known"}) + "\n\n"
                + principal_point_check(work / "synthetic" / "unknown" / "intrinsics" / "pass1" / "sparse" / "0",
                                        scene) + "\n")
    p2s = detected_pose2sim(work / "pose2sim", pose2sim_scene)
    wh = withheld(p2s, work / "pose2sim" / "withheld")
    runs = {"known": run(p2s, work / "pose2sim" / "known", "none"),
            "unknown": run(wh, work / "pose2sim" / "unknown", "none", "unknown")}
    rows = {k: row(p2s, work / "pose2sim" / k, runs[k], work / "pose2sim" / "known", 4) for k in runs}
    text.append("**Pose2Sim, intrinsics withheld (compared with the Qualisys calibration)**\n\n"
                + runs_table(rows) + "\n\n" + focal_table(p2s, {"unknown": runs["unknown"]}) + "\n")
    return "\n".join(text)


def part_both(work: Path) -> str:
    """The synthetic offsets scene with intrinsics withheld: auto + unknown; and the true offsets
    (FILE) + unknown, which says how much of the error the offsets carry."""
    from pme_sfm.synth.synthesize import main as synthesize

    both = synthesize(work / "scene", preset="default",
                      overrides={"num_frames": 300, "fps": 30.0, "camera_time_offsets_s": SYNTH_OFFSETS_S})
    wh = withheld(both, work / "withheld")
    truth = json.loads((both / "gt" / "info.json").read_text())["time"]["offset_frames"]
    true_file = offsets_file(work / "true_offsets.json", truth)
    outs = {"auto + unknown": work / "auto_unknown", "true offsets (FILE) + unknown": work / "file_unknown",
            f"auto + {FXFY}": work / "auto_unknown_fxfy"}
    runs = {"auto + unknown": run(wh, outs["auto + unknown"], "auto", "unknown"),
            "true offsets (FILE) + unknown": run(wh, outs["true offsets (FILE) + unknown"], true_file, "unknown"),
            f"auto + {FXFY}": run(wh, outs[f"auto + {FXFY}"], "auto", "unknown", {"square_pixels": False})}
    rows = {k: row(both, outs[k], runs[k], None, 5) for k in runs}
    return ("**Synthetic `default`, offsets up to +-3 s and intrinsics withheld, both at once**\n\n"
            + runs_table(rows) + "\n\n" + offsets_table(truth, {"auto": runs["auto + unknown"]}) + "\n\n"
            + focal_table(both, runs) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("-o", "--output", type=Path, required=True)
    p.add_argument("--parts", default="synthetic,pose2sim,synchronised,intrinsics,both")
    p.add_argument("--pose2sim-scene", type=Path, default=None,
                   help="an already detected pose2sim scene folder (else converted and detected here)")
    p.add_argument("--reuse", action="store_true",
                   help="print the tables from the outputs of an earlier run with the same -o (no new runs)")
    args = p.parse_args(argv)
    global REUSE
    REUSE = args.reuse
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
    if "both" in parts:
        out.append(part_both(args.output / "both"))
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
