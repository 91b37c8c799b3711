#!/usr/bin/env python
"""How high PCP can go from a scene's 2D detections, with the GT cameras: a bound, not a method.

    .venv/bin/python tools/pcp_upper_bound.py /tmp/eval/shelf            # MVPose's head rule
    .venv/bin/python tools/pcp_upper_bound.py /tmp/eval/shelf --head-rule voxelpose

For a scene with SHELF15 GT (e.g. `pme-sfm convert shelf`), every scored actor and frame: in each
view the detection closest to the GT projection (median over the limb joints, below 0.3 x the
projected height) is taken as the actor's, then every COCO-17 joint is triangulated (DLT) with the
GT cameras two ways:

- all views: every view whose joint has a score above --min-score;
- best view subset: of all subsets of two or more of those views, the one whose point lands closest
  to the GT joint; the nose (and the ears, with the VoxelPose rule) take the subsets that give the
  head closest to the GT head. This uses the answer, so no per-frame triangulation of these
  detections with the GT cameras scores higher, whatever views it selects; filling or smoothing
  over time can, a little.

Prints PCP (metrics.pcp, the Campus/Shelf protocol) per actor and limb group for both.
"""
from __future__ import annotations

import argparse
import itertools
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import pme_sfm  # noqa: E402,F401  (before pycolmap: see pme_sfm/__init__.py)
from pme_sfm.errors import InputError  # noqa: E402
from pme_sfm.evaluation.metrics import HEAD_RULES, PCP_LIMB_GROUPS, coco17_to_shelf14, pcp  # noqa: E402
from pme_sfm.geometry import linear_triangulation  # noqa: E402
from pme_sfm.scene import load_scene, read_gt  # noqa: E402
from pme_sfm.skeleton import JOINT_INDEX, LAYOUTS  # noqa: E402

SHELF14 = LAYOUTS["SHELF15"][:14]
LIMB_COCO = [JOINT_INDEX[name] for name in SHELF14[:12]]     # Shelf limb joint i = COCO joint LIMB_COCO[i]
HEAD = slice(12, 14)                                         # bottom_head, top_head
NOSE, L_EAR, R_EAR = JOINT_INDEX["nose"], JOINT_INDEX["l_ear"], JOINT_INDEX["r_ear"]


def closest_detection(keypoints: np.ndarray, gt_px: np.ndarray, max_frac: float = 0.3):
    """[P x 17 x 3] detections, [12 x 2] GT limb joints in pixels -> the detection [17 x 3] nearest
    the GT (median distance over shared joints < max_frac x projected height), or None."""
    height = np.nanmax(gt_px[:, 1]) - np.nanmin(gt_px[:, 1])
    best, best_d = None, np.inf
    for det in keypoints:
        limb = det[LIMB_COCO]
        ok = (limb[:, 2] > 0) & np.isfinite(gt_px).all(axis=1)
        if ok.sum() < 4:
            continue
        d = np.median(np.linalg.norm(limb[ok, :2] - gt_px[ok], axis=1))
        if d < best_d:
            best, best_d = det, d
    return best if best_d < max_frac * height else None


def triangulate(P: dict, views: tuple, uv: np.ndarray) -> np.ndarray:
    return linear_triangulation(np.stack([P[c] for c in views]), uv[None], np.ones((1, len(views))))[0]


def subsets(views: list):
    for r in range(2, len(views) + 1):
        yield from itertools.combinations(views, r)


def actor_joints(dets: dict, P: dict, gt14: np.ndarray, min_score: float, head_rule: str):
    """One actor in one frame -> (all-views joints, best-subset joints), each [17 x 3] (NaN = not
    triangulated)."""
    all_views, best = np.full((17, 3), np.nan), np.full((17, 3), np.nan)
    seen = {j: [c for c in dets if dets[c][j, 2] > min_score] for j in range(17)}
    candidates = {}
    for j, views in seen.items():
        if len(views) < 2:
            continue
        candidates[j] = [triangulate(P, s, np.stack([dets[c][j, :2] for c in s])) for s in subsets(views)]
        all_views[j] = candidates[j][-1]          # the last subset is all the views
    best[:] = all_views
    for i, j in enumerate(LIMB_COCO):
        if j in candidates and np.isfinite(gt14[i]).all():
            best[j] = min(candidates[j], key=lambda X: np.linalg.norm(X - gt14[i]))
    # The head joints depend on several COCO joints: choose them one after the other.
    for j in (NOSE, L_EAR, R_EAR) if head_rule == "voxelpose" else (NOSE,):
        if j not in candidates or not np.isfinite(gt14[HEAD]).all():
            continue

        def head_error(X, j=j):
            trial = best.copy()
            trial[j] = X
            return np.nanmean(np.linalg.norm(coco17_to_shelf14(trial, head_rule=head_rule)[HEAD] - gt14[HEAD],
                                             axis=1))
        best[j] = min(candidates[j], key=head_error)
    return all_views, best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path, help="scene folder with gt/ in SHELF15 (pme-sfm convert shelf)")
    ap.add_argument("--head-rule", choices=HEAD_RULES, default="mvpose")
    ap.add_argument("--min-score", type=float, default=0.05, help="joint score a view needs to be used")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname).1s %(name)s: %(message)s")
    try:
        scene, gt = load_scene(args.scene), read_gt(args.scene)
        if gt is None or gt.joint_layout != "SHELF15" or not gt.cam_from_world:
            raise InputError(f"{args.scene}/gt: needs cameras.json and SHELF15 joints3d (pme-sfm convert shelf)")
    except InputError as e:
        raise SystemExit(f"error: {e}")
    actors = tuple(gt.info.get("evaluated_actors", (0, 1, 2)))
    P = {c: scene.cameras[c].K @ np.hstack([R, t[:, None]]) for c, (R, t) in gt.cam_from_world.items()}
    rows = {"all views": {}, "best view subset (uses the GT)": {}}
    for f, people in gt.joints3d.items():
        for actor in actors:
            if actor not in people:
                continue
            gt14 = np.asarray(people[actor], float)[:14]
            dets = {}
            for c in P:
                frame = scene.poses.get(c, {}).get(f)
                if frame is None or not len(frame):
                    continue
                X = np.hstack([gt14[:12], np.ones((12, 1))]) @ P[c].T
                det = closest_detection(frame.keypoints, X[:, :2] / X[:, 2:3])
                if det is not None:
                    dets[c] = det
            for row, joints in zip(rows.values(), actor_joints(dets, P, gt14, args.min_score, args.head_rule)):
                row.setdefault(f, {})[actor] = joints
    header = ["run", "average"] + [f"actor {a}" for a in actors] + list(PCP_LIMB_GROUPS)
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for name, pred in rows.items():
        r = pcp(pred, gt.joints3d, actors=actors, head_rule=args.head_rule)
        cells = [name, f"{r['average']:.2f}"] + [f"{r['per_actor'][a]:.1f}" for a in actors]
        cells += [f"{r['per_limb_group'][g]:.1f}" for g in PCP_LIMB_GROUPS]
        print("| " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
