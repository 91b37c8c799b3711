#!/usr/bin/env python
"""SIFT-only reconstruction of scenes with media, scored against SCENE/gt/cameras.json (markdown table).

    python tools/eval_scene_features.py SCENE [SCENE ...] [--work DIR] [--frames median|N] [--num-frames N]

For each scene: background SIFT (``pme_sfm.scene_features.sift_only_reconstruction``, people
masked when poses/ exist), then camera errors after a similarity alignment on the camera centres
(``pme_sfm.metrics.camera_errors``). Also lists the verified SIFT matches per camera pair, which
tells why cameras are missing when the baselines are wide.
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger("eval_scene_features")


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
    import pycolmap

    from pme_sfm.errors import InputError
    from pme_sfm.metrics import camera_errors
    from pme_sfm.scene import read_cameras, read_gt
    from pme_sfm.scene_features import sift_only_reconstruction

    cameras = read_cameras(scene_dir / "cameras.json")
    gt = read_gt(scene_dir)
    row = {"scene": scene_dir.name, "cameras": len(cameras), "registered": 0, "points": 0}
    t0 = time.perf_counter()
    try:
        model = sift_only_reconstruction(scene_dir, work_dir, config)
    except InputError as e:
        row.update(error=str(e), seconds=time.perf_counter() - t0)
        return row
    row["seconds"] = time.perf_counter() - t0
    row["pairs"] = pair_inliers(work_dir / "database.db")
    rec = pycolmap.Reconstruction(str(model))
    est = {img.name: (np.asarray(img.cam_from_world().rotation.matrix()),
                      np.asarray(img.cam_from_world().translation))
           for img in rec.images.values() if img.has_pose}
    row.update(registered=len(est), points=rec.num_points3D(), names=sorted(est))
    if gt is not None and gt.cam_from_world and len(set(est) & set(gt.cam_from_world)) >= 3:
        err = camera_errors(est, gt.cam_from_world)
        row.update({k: err[k] for k in ("rotation_deg_median", "rotation_deg_max", "position_m_median",
                                        "position_m_max", "position_rel_max", "scale_error_rel")})
    elif gt is not None and len(set(est) & set(gt.cam_from_world)) == 2:
        # two cameras: no similarity to fit; compare the relative pose (rotation, baseline direction)
        a, b = sorted(set(est) & set(gt.cam_from_world))
        from pme_sfm.metrics import rotation_error_deg

        def rel(poses):
            (Ra, ta), (Rb, tb) = poses[a], poses[b]
            R = Rb @ Ra.T
            t = tb - R @ ta
            return R, t / np.linalg.norm(t)

        (Re, te), (Rg, tg) = rel(est), rel(gt.cam_from_world)
        row["relative"] = {"pair": f"{a}-{b}", "rotation_deg": rotation_error_deg(Re, Rg),
                           "baseline_dir_deg": float(np.degrees(np.arccos(np.clip(te @ tg, -1, 1))))}
    return row


def markdown(rows: list[dict]) -> str:
    def f(v, fmt):
        return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)

    lines = ["| scene | registered | 3D points | rot. err. median / max (deg) | position err. median / max (m) "
             "| pos. err. max / scene size | time (s) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['scene']} | {r['registered']} / {r['cameras']} | {r['points']} "
            f"| {f(r.get('rotation_deg_median'), '.2f')} / {f(r.get('rotation_deg_max'), '.2f')} "
            f"| {f(r.get('position_m_median'), '.3f')} / {f(r.get('position_m_max'), '.3f')} "
            f"| {f(r.get('position_rel_max'), '.1%')} | {r['seconds']:.1f} |")
    for r in rows:
        if "error" in r:
            lines.append(f"\n{r['scene']}: {r['error']}")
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
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2
    config = {"frames": args.frames if args.frames == "median" else int(args.frames),
              "num_frames": args.num_frames, "max_image_size": args.max_image_size}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        for scene in args.scenes:
            rows.append(evaluate(scene, work / scene.name, config))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
