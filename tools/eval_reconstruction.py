#!/usr/bin/env python
"""Compare a `pme-sfm reconstruct` output folder with the scene's ground truth.

    python tools/eval_reconstruction.py SCENE OUT                 # evaluate OUT
    python tools/eval_reconstruction.py SCENE OUT --run           # reconstruct into OUT first
    python tools/eval_reconstruction.py SCENE OUT --fixed-gt      # reconstruct with the cameras fixed
                                                                  # to SCENE/gt/cameras.json (paper protocol)

Prints a markdown table: cameras registered, camera rotation / position errors after a similarity
alignment (est -> GT, fitted on the camera centres), relative scale error of the metric output,
MPJPE (COCO-17 GT, after that alignment), PCP with the Shelf/Campus protocol (SHELF15 GT).
Estimated person ids are mapped to GT ids by a minimum-cost assignment of mean joint errors.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

from pme_sfm.metrics import camera_errors, mpjpe, pcp
from pme_sfm.scene import read_gt, read_skeletons

logger = logging.getLogger("eval_reconstruction")


def read_poses(out: Path) -> dict:
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    poses = {}
    for img in rec.images.values():
        if img.has_pose:
            m = img.cam_from_world().matrix()
            poses[img.name] = (m[:, :3], m[:, 3])
    return poses


def map_ids(pred: dict, gt: dict, to_gt_layout) -> dict[int, int]:
    """{pred id: gt id} by a minimum-cost assignment of mean joint errors over shared frames."""
    from scipy.optimize import linear_sum_assignment

    pids = sorted({p for people in pred.values() for p in people})
    gids = sorted({g for people in gt.values() for g in people})
    if not pids or not gids:
        return {}
    total = np.zeros((len(pids), len(gids)))
    count = np.zeros_like(total)
    for f, people in pred.items():
        for a, p in enumerate(pids):
            if p not in people:
                continue
            P = to_gt_layout(people[p])
            for b, g in enumerate(gids):
                if f in gt and g in gt[f]:
                    e = np.linalg.norm(P - gt[f][g][:len(P)], axis=-1)
                    e = e[np.isfinite(e)]
                    if len(e):
                        total[a, b] += e.mean()
                        count[a, b] += 1
    cost = np.where(count > 0, total / np.maximum(count, 1), 1e6)
    rows, cols = linear_sum_assignment(cost)
    return {pids[r]: gids[c] for r, c in zip(rows, cols) if cost[r, c] < 1e6}


def evaluate(scene: Path, out: Path) -> dict:
    gt = read_gt(scene)
    if gt is None or not gt.cam_from_world:
        raise SystemExit(f"{scene}/gt/cameras.json: no ground truth to compare with")
    report = json.loads((out / "report.json").read_text())
    est = read_poses(out)
    cam = camera_errors(est, gt.cam_from_world, align="similarity")
    sim = cam["similarity"]
    skel = read_skeletons(out / "skeletons.jsonl")
    aligned = {f: {p: sim.apply(j) for p, j in people.items()} for f, people in skel.items()}
    res = {"registered": f"{len(cam['registered'])}/{len(gt.cam_from_world)}",
           "missing": cam["missing"],
           "rotation_deg_median": cam["rotation_deg_median"], "rotation_deg_max": cam["rotation_deg_max"],
           "position_m_median": cam["position_m_median"], "position_m_max": cam["position_m_max"],
           "position_rel_max": cam["position_rel_max"], "scene_size_m": cam["scene_size_m"],
           "scale_error_rel": cam["scale_error_rel"],
           "reprojection_px": report["mean_reprojection_error_px"], "points3D": report["num_points3D"],
           "mapper": report["mapper"], "reconstruct_s": round(sum(report["timings_s"].values()), 2)}
    if gt.joint_layout == "COCO17" and gt.joints3d:
        ids = map_ids(aligned, gt.joints3d, lambda j: j)
        pred, truth = [], []
        for f, people in aligned.items():
            for p, j in people.items():
                g = ids.get(p)
                if g is not None and f in gt.joints3d and g in gt.joints3d[f]:
                    pred.append(j)
                    truth.append(gt.joints3d[f][g])
        if pred:
            res["mpjpe_mm"] = 1000 * mpjpe(np.stack(pred), np.stack(truth))
            body = list(__import__("pme_sfm.skeleton", fromlist=["BODY_JOINTS"]).BODY_JOINTS)
            res["mpjpe_body_mm"] = 1000 * mpjpe(np.stack(pred)[:, body], np.stack(truth)[:, body])
        res["pcp"] = pcp(aligned, gt.joints3d, actors=sorted(ids.values()))["average"]
    elif gt.joint_layout == "SHELF15" and gt.joints3d:
        actors = tuple(gt.info.get("evaluated_actors", (0, 1, 2)))
        r = pcp(aligned, gt.joints3d, actors=actors)
        res["pcp"] = r["average"]
        res["pcp_per_actor"] = {int(k): round(float(v), 1) for k, v in r["per_actor"].items()}
    return res


def markdown(rows: dict[str, dict]) -> str:
    cols = ["registered", "rotation_deg_max", "position_m_max", "position_rel_max", "scale_error_rel",
            "mpjpe_mm", "pcp", "reprojection_px", "points3D", "reconstruct_s"]
    fmt = {"rotation_deg_max": "{:.3f}", "position_m_max": "{:.4f}", "position_rel_max": "{:.2%}",
           "scale_error_rel": "{:.2%}", "mpjpe_mm": "{:.1f}", "pcp": "{:.1f}", "reprojection_px": "{:.2f}"}
    lines = ["| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append("-" if v is None or (isinstance(v, float) and not np.isfinite(v))
                         else fmt.get(c, "{}").format(v))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--run", action="store_true", help="run `reconstruct` into OUT first")
    ap.add_argument("--fixed-gt", action="store_true",
                    help="also reconstruct into OUT_fixed with the cameras fixed to the GT calibration")
    ap.add_argument("--identities", type=Path, default=None,
                    help="identities for --run/--fixed-gt (default SCENE/identities.jsonl, else SCENE/gt/)")
    ap.add_argument("--config", type=json.loads, default={}, help="reconstruct options as JSON")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON too")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2
    from pme_sfm.reconstruction import reconstruct

    ids = args.identities
    if ids is None:
        ids = args.scene / "identities.jsonl"
        if not ids.is_file():
            ids = args.scene / "gt" / "identities.jsonl"
    rows = {}
    if args.run:
        reconstruct.main(args.scene, ids, args.out, args.config)
    rows["estimated cameras"] = evaluate(args.scene, args.out)
    if args.fixed_gt:
        gt = read_gt(args.scene)
        fixed = {n: [R.tolist(), t.tolist()] for n, (R, t) in gt.cam_from_world.items()}
        out_fixed = args.out.with_name(args.out.name + "_fixed")
        reconstruct.main(args.scene, ids, out_fixed, {**args.config, "fixed_cam_from_world": fixed})
        rows["cameras fixed to GT"] = evaluate(args.scene, out_fixed)
    print(markdown(rows))
    if args.json:
        print(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
