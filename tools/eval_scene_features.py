#!/usr/bin/env python
"""Background SIFT only vs joints only vs both in one reconstruction, scored against SCENE/gt (markdown).

    python tools/eval_scene_features.py SCENE [SCENE ...] [--work DIR] [--modes sift,joints,both]
        [--gt-identities] [--frames median|N] [--num-frames N]

For each scene:
(a) ``sift``: background SIFT only, as plain COLMAP (``tools/sift_baseline.py``,
    people masked when poses/ exist);
(b) ``joints``: ``pme-sfm match`` then ``pme-sfm reconstruct --no-scene-features``;
(c) ``both``: the same identities, ``pme-sfm reconstruct --scene-features`` (SIFT and joints in
    the same COLMAP images, one mapping and bundle adjustment).
Camera errors after a similarity alignment on the camera centres (``pme_sfm.evaluation.metrics.camera_errors``),
MPJPE for (b, c) when the GT has COCO-17 joints, and for synthetic textured scenes (gt/info.json
"background") the median distance of the scene points to the rendered surfaces.
``--gt-identities`` uses SCENE/gt/identities.jsonl instead of the match stage.
Also lists the verified SIFT matches per camera pair (SIFT only), which tells why cameras are
missing when the baselines are wide.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger("eval_scene_features")


def scene_label(scene_dir: Path) -> str:
    """The scene's name: its folder's, or the parent's for eval_real's OUT/<name>/scene layout."""
    scene_dir = Path(scene_dir).resolve()
    return scene_dir.parent.name if scene_dir.name == "scene" else scene_dir.name


def pair_inliers(database_path: Path) -> dict[str, int]:
    """{"camA-camB": verified matches} from a COLMAP database."""
    import pycolmap

    out = {}
    with pycolmap.Database.open(str(database_path)) as db:
        names = {img.image_id: img.name for img in db.read_all_images()}
        pair_ids, tvgs = db.read_two_view_geometries()
        for pid, tvg in zip(pair_ids, tvgs):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            out[f"{names[a]}-{names[b]}"] = len(tvg.inlier_matches)
    return out


def evaluate(scene_dir: Path, work_dir: Path, config: dict) -> dict:
    """(a) SIFT only."""
    import pycolmap

    from pme_sfm.errors import InputError
    from pme_sfm.evaluation.ground_truth import model_cam_from_world
    from pme_sfm.evaluation.metrics import camera_errors
    from pme_sfm.scene import read_cameras, read_gt
    from sift_baseline import sift_only_reconstruction

    cameras = read_cameras(scene_dir / "cameras.json")
    gt = read_gt(scene_dir)
    row = {"scene": scene_label(scene_dir), "mode": "SIFT only", "cameras": len(cameras), "registered": 0, "points": 0}
    t0 = time.perf_counter()
    try:
        model = sift_only_reconstruction(scene_dir, work_dir, config)
    except InputError as e:
        row.update(error=str(e), seconds=time.perf_counter() - t0)
        return row
    row["seconds"] = time.perf_counter() - t0
    row["pairs"] = pair_inliers(work_dir / "database.db")
    rec = pycolmap.Reconstruction(str(model))
    est = model_cam_from_world(rec)
    row.update(registered=len(est), points=rec.num_points3D(), names=sorted(est))
    if gt is not None and gt.cam_from_world and len(set(est) & set(gt.cam_from_world)) >= 3:
        err = camera_errors(est, gt.cam_from_world)
        row.update({k: err[k] for k in ("rotation_deg_median", "rotation_deg_max", "position_m_median",
                                        "position_m_max", "position_rel_max", "scale_error_rel")})
    elif gt is not None and len(set(est) & set(gt.cam_from_world)) == 2:
        # two cameras: no similarity to fit; compare the relative pose (rotation, baseline direction)
        a, b = sorted(set(est) & set(gt.cam_from_world))
        from pme_sfm.evaluation.metrics import rotation_error_deg

        def rel(poses):
            (Ra, ta), (Rb, tb) = poses[a], poses[b]
            R = Rb @ Ra.T
            t = tb - R @ ta
            return R, t / np.linalg.norm(t)

        (Re, te), (Rg, tg) = rel(est), rel(gt.cam_from_world)
        row["relative"] = {"pair": f"{a}-{b}", "rotation_deg": rotation_error_deg(Re, Rg),
                           "baseline_dir_deg": float(np.degrees(np.arccos(np.clip(te @ tg, -1, 1))))}
    return row


def scene_point_distances(scene_dir: Path, out: Path, similarity) -> dict:
    """Median / 90th-percentile distance (m) of the model's scene points to the rendered planes."""
    import pycolmap

    from pme_sfm.export.pointcloud import model_scene_points
    from pme_sfm.scene import read_gt
    from pme_sfm.synth.render import Plane, distance_to_planes

    gt = read_gt(scene_dir)
    background = (gt.info or {}).get("background") if gt is not None else None
    report = json.loads((out / "report.json").read_text())
    offsets = report.get("scene_features", {}).get("joint_row_offset")
    if not background or not offsets:
        return {}
    planes = [Plane(**{k: tuple(v) if isinstance(v, list) else v for k, v in p.items()})
              for p in background["planes"]]
    pts, _ = model_scene_points(pycolmap.Reconstruction(str(out / "sparse" / "0")), offsets)
    if not len(pts):
        return {}
    d = distance_to_planes(similarity.apply(pts), planes)
    return {"plane_dist_m_median": float(np.median(d)), "plane_dist_m_p90": float(np.percentile(d, 90))}


def evaluate_joints(scene_dir: Path, work_dir: Path, identities: Path, scene_features: bool,
                    sift_config: dict) -> dict:
    """(b) joints only / (c) both: ``pme_sfm.reconstruction.reconstruct.main`` scored by ``pme_sfm.evaluation.ground_truth``."""
    from pme_sfm.errors import InputError
    from pme_sfm.evaluation.ground_truth import read_cam_from_world
    from pme_sfm.evaluation.metrics import camera_errors
    from pme_sfm.reconstruction import reconstruct
    from pme_sfm.scene import read_cameras, read_gt

    cameras = read_cameras(scene_dir / "cameras.json")
    row = {"scene": scene_label(scene_dir), "mode": "joints + SIFT" if scene_features else "joints only",
           "cameras": len(cameras), "registered": 0, "points": 0}
    out = work_dir / ("both" if scene_features else "joints")
    t0 = time.perf_counter()
    try:
        reconstruct.main(scene_dir, identities, out, {"scene_features": scene_features,
                                                      "scene_feature_options": sift_config})
    except reconstruct.ReconstructionError as e:
        row.update(error=str(e), seconds=time.perf_counter() - t0)
        return row
    row["seconds"] = time.perf_counter() - t0
    report = json.loads((out / "report.json").read_text())
    row.update(registered=len(report["cameras_registered"]), points=report["num_points3D"])
    sf = report.get("scene_features", {})
    if sf.get("enabled"):
        row["points"] = f"{sf['num_scene_points3D']} SIFT + {sf['num_joint_points3D']} joints"
    gt = read_gt(scene_dir)
    est = read_cam_from_world(out)
    if gt is None or len(set(est) & set(gt.cam_from_world)) < 3:
        return row
    err = camera_errors(est, gt.cam_from_world)
    row.update({k: err[k] for k in ("rotation_deg_median", "rotation_deg_max", "position_m_median",
                                    "position_m_max", "position_rel_max", "scale_error_rel")})
    try:
        from pme_sfm.evaluation.ground_truth import evaluate as evaluate_output

        figures = evaluate_output(scene_dir, out)
        if "mpjpe_mm" in figures:
            row["mpjpe_mm"] = figures["mpjpe_mm"]
    except (ValueError, KeyError, InputError) as e:
        logger.warning("%s: no joint errors (%s)", scene_dir, e)
    row.update(scene_point_distances(scene_dir, out, err["similarity"]))
    return row


def markdown(rows: list[dict]) -> str:
    def f(v, fmt):
        return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)

    lines = ["| scene | method | registered | 3D points | rot. err. median / max (deg) "
             "| position err. median / max (m) | pos. err. max / scene size | MPJPE (mm) "
             "| scene points to surfaces, median (m) | time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r.get('mode', 'SIFT only')} | {r['registered']} / {r['cameras']} | {r['points']} "
            f"| {f(r.get('rotation_deg_median'), '.3f')} / {f(r.get('rotation_deg_max'), '.3f')} "
            f"| {f(r.get('position_m_median'), '.4f')} / {f(r.get('position_m_max'), '.4f')} "
            f"| {f(r.get('position_rel_max'), '.2%')} | {f(r.get('mpjpe_mm'), '.1f')} "
            f"| {f(r.get('plane_dist_m_median'), '.4f')} | {r['seconds']:.1f} |")
    for r in rows:
        if "error" in r:
            lines.append(f"\n{r['scene']} ({r.get('mode', 'SIFT only')}): {r['error']}")
        if r.get("relative"):
            rr = r["relative"]
            lines.append(f"\n{r['scene']}: only {rr['pair']} registered; relative rotation error "
                         f"{rr['rotation_deg']:.2f} deg, baseline direction error {rr['baseline_dir_deg']:.2f} deg")
        if r.get("pairs"):
            pairs = ", ".join(f"{k} {v}" for k, v in sorted(r["pairs"].items()))
            lines.append(f"\n{r['scene']} verified SIFT matches per pair: {pairs}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scenes", nargs="+", type=Path)
    parser.add_argument("--work", type=Path, default=None, help="keep the models here (default: temporary)")
    parser.add_argument("--frames", default="median", help="'median' or a frame index")
    parser.add_argument("--num-frames", type=int, default=9)
    parser.add_argument("--max-image-size", type=int, default=2000)
    parser.add_argument("--modes", default="sift,joints,both",
                        help="comma-separated subset of sift (SIFT only), joints (joints only), both")
    parser.add_argument("--gt-identities", action="store_true",
                        help="use SCENE/gt/identities.jsonl instead of running the match stage")
    args = parser.parse_args(argv)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if set(modes) - {"sift", "joints", "both"}:
        parser.error(f"--modes: unknown {sorted(set(modes) - {'sift', 'joints', 'both'})}")
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2
    config = {"frames": args.frames if args.frames == "median" else int(args.frames),
              "num_frames": args.num_frames, "max_image_size": args.max_image_size}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        for scene in args.scenes:
            if "sift" in modes:
                rows.append(evaluate(scene, work / scene_label(scene) / "sift", config))
            if {"joints", "both"} & set(modes):
                identities = scene / "gt" / "identities.jsonl"
                if not args.gt_identities:
                    from pme_sfm.matching import match_people

                    identities = match_people.main(scene, work / scene_label(scene) / "match", {"overwrite": True})
                for mode in ("joints", "both"):
                    if mode in modes:
                        rows.append(evaluate_joints(scene, work / scene.name, identities, mode == "both", config))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
