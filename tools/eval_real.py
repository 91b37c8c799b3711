#!/usr/bin/env python
"""The real end-to-end runs: images/videos -> detect -> match -> reconstruct, checked against
the calibrations of the real datasets in ../shared/data.

    .venv/bin/python tools/eval_real.py -o outputs/real                    # both scenes
    .venv/bin/python tools/eval_real.py -o outputs/real --scenes pizza     # one
    .venv/bin/python tools/eval_real.py -o outputs/real --max-frames 30    # quicker pose2sim
    .venv/bin/python tools/eval_real.py -o outputs/real --figure-dir docs  # + docs/<scene>_matched_people.png

Scenes:
- pose2sim: Pose2Sim's Demo_SinglePerson, 4 real videos of one person (bystanders in two
  views), Qualisys calibration. Intrinsics from it; extrinsics estimated and compared.
- pizza: CMU Panoptic "pizza", 5 real views of 4 people at ONE instant. A single instant gives
  at most ~4 people x 12 joints per camera pair; the reconstruction's pair thresholds adapt to
  that by themselves (``min_num_matches`` / ``min_num_inliers`` "auto"). Both scenes run with the
  defaults of ``pme-sfm run``.

Per scene the tool converts the dataset into OUT/<scene>/scene, runs the detection (timed), then
``pme-sfm run``'s pipeline into OUT/<scene>/result (matching, reconstruction, overlays in
OUT/<scene>/result/overlays/), and prints markdown tables: cameras registered, rotation and
position errors after a similarity alignment (tools/eval_reconstruction.py's figures), how well
the matched people agree with the GT calibration (triangulated with the GT cameras, each matched
person view reprojects within ``--match-tolerance-px``), and the stage timings.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

logger = logging.getLogger("eval_real")

REPO = Path(__file__).resolve().parents[1]
SHARED_ENV = "PME_SFM_SHARED"

SCENES = ("pose2sim", "pizza")


def shared_dir() -> Path:
    return Path(os.environ.get(SHARED_ENV) or REPO.parent / "shared")


# ----------------------------------------------------------------------------- checks

def match_consistency(scene, identities: dict, cam_from_world: dict, min_score: float = 0.3
                      ) -> list[dict]:
    """Each matched person view checked against the GT calibration.

    Per (frame, id) the joints scoring >= ``min_score`` in >= 2 of its views are triangulated
    (DLT) with the GT cameras; a view's error is the median reprojection error of its joints.
    A view matched to the wrong person reprojects far off (tens to hundreds of pixels).
    Returns [{frame, id, camera, person, error_px, views}] (error NaN without a shared joint).
    """
    from pme_sfm.geometry import linear_triangulation

    rows = []
    for f in scene.frames:
        members: dict[int, list[tuple[str, int]]] = {}
        for cam in scene.camera_names:
            ids = identities.get((cam, f))
            if ids is None:
                continue
            for d, i in enumerate(ids):
                if i >= 0:
                    members.setdefault(int(i), []).append((cam, d))
        for pid, mem in members.items():
            errs: dict[tuple[str, int], list[float]] = {m: [] for m in mem}
            for j in range(17):
                obs = [(c, d, scene.poses[c][f].keypoints[d, j]) for c, d in mem
                       if scene.poses[c][f].keypoints[d, j, 2] >= min_score and c in cam_from_world]
                if len(obs) < 2:
                    continue
                P = np.stack([np.hstack([cam_from_world[c][0], cam_from_world[c][1][:, None]])
                              for c, _, _ in obs])
                xy = np.stack([scene.cameras[c].undistort_to_normalized(k[None, :2])[0] for c, _, k in obs])
                X = linear_triangulation(P, xy[None], np.ones((1, len(obs))))[0]
                for c, d, k in obs:
                    R, t = cam_from_world[c]
                    errs[(c, d)].append(float(np.linalg.norm(scene.cameras[c].project((R @ X + t)[None])[0]
                                                             - k[:2])))
            for (c, d), e in errs.items():
                rows.append({"frame": f, "id": pid, "camera": c, "person": d, "views": len(mem),
                             "error_px": float(np.median(e)) if e else float("nan")})
    return rows


def summarize_consistency(rows: list[dict], tolerance_px: float) -> dict:
    err = np.array([r["error_px"] for r in rows if np.isfinite(r["error_px"])])
    return {"matched_views": len(rows),
            "consistent_frac": float((err <= tolerance_px).mean()) if len(err) else float("nan"),
            "median_px": float(np.median(err)) if len(err) else float("nan")}


# ----------------------------------------------------------------------------- runs

def run_scene(name: str, out: Path, models_dir: Path, data_dir: Path, every: int = 1,
              max_frames: int | None = None, workers: int | None = None, overwrite: bool = False,
              tolerance_px: float = 25.0, detect_conf: dict | None = None, run_conf: dict | None = None,
              result_name: str = "result") -> dict:
    """Convert, detect, run the pipeline and evaluate one real scene -> figures.

    run_conf: options of ``pme-sfm run`` (e.g. {"reconstruct": {...}}), results in OUT/<scene>/<result_name>;
    the detections of OUT/<scene>/scene are reused unless ``overwrite``."""
    from pme_sfm import pipeline
    from pme_sfm.detect import detect_people
    from pme_sfm.datasets.convert import main as convert
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.scene import load_scene, read_gt, read_identities

    scene_dir, result_dir = out / name / "scene", out / name / result_name
    if overwrite or not (scene_dir / "cameras.json").is_file():
        if name == "pose2sim":
            convert("pose2sim", data_dir / "pose2sim_single", scene_dir, {"media": "symlink"}, overwrite=True)
        else:
            convert("pizza", data_dir / "panoptic_pizza", scene_dir, {}, overwrite=True)
    timings = {}
    if overwrite or not (scene_dir / "poses").is_dir():
        t0 = time.perf_counter()
        detect_people.main(scene_dir, {**(detect_conf or {}), "models_dir": str(models_dir), "every": every,
                                       "max_frames": max_frames, "workers": workers,
                                       "overwrite": True, "progress": False})
        timings["detect_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pipeline.main(scene_dir, result_dir, {**(run_conf or {}), "overwrite": True})
    timings["match_reconstruct_overlays_s"] = time.perf_counter() - t0
    match_report = json.loads((result_dir / "matching.json").read_text())
    recon_report = json.loads((result_dir / "report.json").read_text())
    timings["match_s"] = match_report["timing"]["total_s"]
    timings["reconstruct_s"] = sum(recon_report["timings_s"].values())

    figures = evaluate(scene_dir, result_dir)
    scene = load_scene(scene_dir)
    gt = read_gt(scene_dir)
    cons = summarize_consistency(match_consistency(scene, read_identities(result_dir / "identities.jsonl"),
                                                   gt.cam_from_world), tolerance_px)
    n_frames = len(scene.frames)
    return {"figures": figures, "consistency": cons, "timings": timings,
            "num_people": match_report["num_people"], "identities": match_report["counts"]["identities"],
            "frames": n_frames, "overlays": [str(result_dir / "overlays" / "all_views.jpg")],
            "not_registered": recon_report["cameras_not_registered"]}


def write_figure(work: Path, path: Path) -> Path:
    """The matched people of every view on a blank canvas, tiled, as a PNG."""
    import cv2

    from pme_sfm.export.overlays import render_views, views_sheet
    from pme_sfm.scene import read_identities

    frame, views = render_views(work / "scene", read_identities(work / "result" / "identities.jsonl"),
                                background="blank")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), views_sheet(frame, views), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{path}: could not write the figure")
    return path


def format_tables(results: dict[str, dict], tolerance_px: float) -> str:
    from pme_sfm.evaluation.ground_truth import format_table

    lines = ["Cameras (errors after a similarity alignment to the calibration):", "",
             format_table({n: r["figures"] for n, r in results.items()}), "",
             f"Matching against the GT calibration (view consistent = reprojects within {tolerance_px:g} px):", "",
             "| scene | frames | K | identities | matched views | consistent | median px |",
             "|---|---|---|---|---|---|---|"]
    for n, r in results.items():
        c = r["consistency"]
        lines.append(f"| {n} | {r['frames']} | {r['num_people']} | {r['identities']} | {c['matched_views']} | "
                     f"{c['consistent_frac']:.1%} | {c['median_px']:.1f} |")
    lines += ["", "Timings (s):", "", "| scene | detect | match | reconstruct | match+reconstruct+overlays |",
              "|---|---|---|---|---|"]
    for n, r in results.items():
        t = r["timings"]
        cells = [t.get(k) for k in ("detect_s", "match_s", "reconstruct_s", "match_reconstruct_overlays_s")]
        lines.append(f"| {n} | " + " | ".join("-" if v is None else f"{v:.1f}" for v in cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", type=Path, required=True, help="work folder (scenes and results)")
    ap.add_argument("--scenes", nargs="+", choices=SCENES, default=list(SCENES))
    ap.add_argument("--data", type=Path, default=None, help=f"real data (default ${SHARED_ENV}/data or ../shared/data)")
    ap.add_argument("--models-dir", type=Path, default=None, help="ONNX models (default ../shared/models)")
    ap.add_argument("--every", type=int, default=1, help="pose2sim: process every N-th frame")
    ap.add_argument("--max-frames", type=int, default=None, help="pose2sim: at most N frames per camera")
    ap.add_argument("--workers", type=int, default=None,
                    help="detection workers (default: detect's, one per CPU core)")
    ap.add_argument("--match-tolerance-px", type=float, default=25.0)
    ap.add_argument("--overwrite", action="store_true", help="redo conversion and detection")
    ap.add_argument("--detect-config", type=json.loads, default={},
                    help='detect options as JSON, e.g. \'{"pose_nms_frac": null}\' (keep repeated poses)')
    ap.add_argument("--run-config", type=json.loads, default={},
                    help='options of `pme-sfm run` as JSON, e.g. \'{"reconstruct": {"smooth_2d_frames": 5}}\'')
    ap.add_argument("--result-name", default="result",
                    help="results go to OUT/<scene>/NAME (variants side by side, detections reused)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON too")
    ap.add_argument("--figure-dir", type=Path, default=None,
                    help="also write <scene>_matched_people.png: every view's matched people on a blank "
                         "canvas (no dataset pixels, so it can go into the docs), e.g. docs/")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2
    data = args.data or shared_dir() / "data"
    models = args.models_dir or shared_dir() / "models"
    results = {}
    for name in args.scenes:
        every, max_frames = (args.every, args.max_frames) if name == "pose2sim" else (1, None)
        results[name] = run_scene(name, args.output, models, data, every, max_frames, args.workers,
                                  args.overwrite, args.match_tolerance_px, args.detect_config,
                                  args.run_config, args.result_name)
    print(format_tables(results, args.match_tolerance_px))
    if args.figure_dir:
        for name in results:
            print(f"\n{name}: figure {write_figure(args.output / name, args.figure_dir / f'{name}_matched_people.png')}")
    for n, r in results.items():
        print(f"\n{n}: overlays {', '.join(r['overlays'])}")
        for cam, why in r["not_registered"].items():
            print(f"{n}: {cam} not registered: {why}")
    if args.json:
        print(json.dumps(results, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
