#!/usr/bin/env python
"""What the 2D joints allow: the camera errors of `reconstruct` when a real scene's matched joints
are replaced by exact projections of its people plus the 2D model's own errors, scaled.

    .venv/bin/python tools/eval_2d_limit.py SCENE --identities IDS -o OUT [--scales 0,0.25,0.5,1] [--seeds 0,1,2]

SCENE has a calibration (SCENE/gt/cameras.json) and the detections of a run; IDS is that run's
identities.jsonl (e.g. ``tools/eval_real.py``'s OUT/pose2sim/scene and OUT/pose2sim/result/identities.jsonl).

1. Every matched joint (score >= ``--min-score`` in two or more views of one id) is triangulated with
   the TRUE cameras (the robust DLT, outlier views beyond ``--max-error-px`` left out): a 3D person
   consistent with the calibration.
2. Its residuals, detected pixel minus the projection, are the 2D model's errors as far as the cameras
   can see them (a residual along the epipolar geometry of the true cameras is absorbed by the point).
3. Per scale s: the joints are set to projection + s x residual and `reconstruct` runs with IDS on the
   changed scene, with the defaults. "own": each joint keeps its own residual (s = 1 gives the real
   joints back, restricted to those triangulated); "shuffled": the residual vectors are permuted over
   all joints (seeds), which keeps their sizes and removes their pattern (a joint type's or a
   tracklet's consistent offset); "own - camera shift": each keeps its own residual minus its camera's
   mean residual (an image-wide shift per camera, e.g. a principal point or a time offset against the
   calibration, taken out); "own - camera x joint shift": minus the mean residual of its joint type in
   its camera (a model's view-dependent offset of a joint, taken out). Joints that did not triangulate
   get score 0.
The table gives the residuals' median and the largest / median camera rotation error after a
similarity alignment, the largest position error relative to the camera spread (as ``eval_real``).
So it answers: how good must the 2D joints be for the cameras to reach a target, on this scene's
motion and views.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

logger = logging.getLogger("eval_2d_limit")


def consistent_people(scene, identities: dict, cam_from_world: dict, min_score: float, max_error_px: float):
    """Matched joints triangulated with the true cameras.

    Returns {(camera, frame): (entries [K], joints [K], projected px [K x 2])} for every observation that
    the robust DLT kept (entries index the frame's pose entries)."""
    from pme_sfm.geometry import triangulate_dlt

    names = [c for c in scene.camera_names if c in cam_from_world]
    rows: dict[tuple[int, int, int], dict[int, tuple[int, np.ndarray]]] = {}
    for ci, cam in enumerate(names):
        for frame, pf in scene.poses.get(cam, {}).items():
            ids = identities.get((cam, frame))
            if ids is None:
                continue
            for entry, pid in enumerate(ids):
                if pid < 0 or (ids == pid).sum() > 1:  # unmatched, or one id twice in a view
                    continue
                for j in np.flatnonzero(pf.keypoints[entry, :, 2] >= min_score):
                    rows.setdefault((frame, int(pid), int(j)), {})[ci] = (entry, pf.keypoints[entry, j, :2])
    keys = [k for k, views in rows.items() if len(views) >= 2]
    uv = np.zeros((len(keys), len(names), 2))
    valid = np.zeros((len(keys), len(names)), bool)
    for n, k in enumerate(keys):
        for ci, (_, xy) in rows[k].items():
            uv[n, ci] = scene.cameras[names[ci]].undistort_to_normalized(xy[None])[0]
            valid[n, ci] = True
    P = np.stack([np.c_[cam_from_world[c][0], cam_from_world[c][1]] for c in names])
    focal = np.array([0.5 * (scene.cameras[c].K[0, 0] + scene.cameras[c].K[1, 1]) for c in names])
    X, used, _ = triangulate_dlt(P, uv, valid, focal, max_error_px)
    out: dict[tuple[str, int], list] = {}
    for ci, cam in enumerate(names):
        R, t = cam_from_world[cam]
        take = np.flatnonzero(used[:, ci])
        if not len(take):
            continue
        px = scene.cameras[cam].project(X[take] @ np.asarray(R).T + np.asarray(t))
        for n, p in zip(take, px):
            frame, _, j = keys[n]
            entry = rows[keys[n]][ci][0]
            out.setdefault((cam, frame), []).append((entry, j, p))
    return {key: (np.array([e for e, _, _ in v]), np.array([j for _, j, _ in v]), np.array([p for _, _, p in v]))
            for key, v in out.items()}


def residual_scene(scene, consistent: dict, scale: float, kind: str, shuffle_seed: int | None):
    """The scene's poses with every consistent joint at projection + scale x residual and every other
    joint of a matched view at score 0. ``kind``: "own" (each joint its own residual), "shuffled"
    (the residuals permuted over all joints with ``shuffle_seed``), "own - camera shift" (each its own
    minus the mean residual of its camera), "own - camera x joint shift" (minus the mean residual of its
    joint type in its camera). Returns (poses, median residual px before scaling)."""
    from pme_sfm.scene import PoseFrame

    order = sorted(consistent)
    residuals = np.concatenate([scene.poses[c][f].keypoints[consistent[(c, f)][0], consistent[(c, f)][1], :2]
                                - consistent[(c, f)][2] for c, f in order])
    if kind == "shuffled":
        residuals = residuals[np.random.default_rng(shuffle_seed).permutation(len(residuals))]
    elif kind in ("own - camera shift", "own - camera x joint shift"):
        # the mean residual of each camera (or of each joint type in each camera) taken out
        per_camera = kind == "own - camera shift"
        group = np.concatenate([[c if per_camera else f"{c}/{j}" for j in consistent[(c, f)][1]] for c, f in order])
        group = np.unique(group, return_inverse=True)[1]
        shift = np.stack([np.bincount(group, weights=residuals[:, k]) / np.bincount(group) for k in range(2)], 1)
        residuals = residuals - shift[group]
    poses = {c: {f: PoseFrame(pf.keypoints.copy(), pf.features) for f, pf in frames.items()}
             for c, frames in scene.poses.items()}
    start = 0
    for c, f in order:
        entries, joints, projected = consistent[(c, f)]
        kps = poses[c][f].keypoints
        keep = np.zeros(kps.shape[:2], bool)
        keep[entries, joints] = True
        matched = np.unique(entries)
        kps[matched, :, 2] = np.where(keep[matched], kps[matched, :, 2], 0.0)
        kps[entries, joints, :2] = projected + scale * residuals[start:start + len(entries)]
        start += len(entries)
    return poses, float(np.median(np.linalg.norm(residuals, axis=1)))


def run_variant(scene, gt, poses, identities_path: Path, out: Path) -> dict:
    """``reconstruct`` on ``scene`` with ``poses`` (written to OUT/scene with the GT) and its figures against the GT."""
    from pme_sfm.errors import StageError
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.reconstruction import reconstruct
    from pme_sfm.scene import write_scene

    variant_scene = write_scene(out / "scene", scene.cameras, poses, gt=gt)
    try:
        result = reconstruct.main(variant_scene, identities_path, out / "result", {"overwrite": True})
    except StageError as e:
        return {"registered": "none", "error": str(e).splitlines()[0][:80]}
    return evaluate(variant_scene, result)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path, help="scene folder with gt/cameras.json and the run's poses")
    parser.add_argument("--identities", type=Path, required=True, help="the run's identities.jsonl")
    parser.add_argument("-o", "--output", type=Path, required=True, help="folder for the changed scenes and runs")
    parser.add_argument("--scales", default="0,0.25,0.5,1", help="multiples of the residuals (comma-separated)")
    parser.add_argument("--seeds", default="0,1,2", help="permutation seeds of the shuffled residuals")
    parser.add_argument("--min-score", type=float, default=0.3, help="joints scoring lower are not used")
    parser.add_argument("--max-error-px", type=float, default=25.0,
                        help="views of a joint further off the true cameras' point are outliers")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from pme_sfm.scene import load_scene, read_gt, read_identities
    import pycolmap  # after pme_sfm

    pycolmap.logging.minloglevel = 2  # COLMAP's INFO lines drown the table
    scene = load_scene(args.scene, features=False)
    gt = read_gt(args.scene)
    if gt is None or not gt.cam_from_world:
        print(f"{args.scene}/gt/cameras.json: no calibration to compare with", file=sys.stderr)
        return 2
    identities = read_identities(args.identities)
    consistent = consistent_people(scene, identities, gt.cam_from_world, args.min_score, args.max_error_px)
    n_obs = sum(len(v[0]) for v in consistent.values())
    print(f"\n{args.scene}: {n_obs} matched joint observations consistent with the calibration "
          f"(within {args.max_error_px:g} px of the true cameras' point)\n")
    print("| residuals | scale | seed | median residual px (scaled) | registered | rotation_deg_max | "
          "rotation_deg_median | position_rel_max |")
    print("|---|---|---|---|---|---|---|---|")
    rows = []
    for scale in [float(s) for s in args.scales.split(",")]:
        variants = [("own", None)]  # at scale 0 every kind is the exact projections
        if scale > 0:
            variants += [("own - camera shift", None), ("own - camera x joint shift", None)]
            variants += [("shuffled", int(s)) for s in args.seeds.split(",")]
        for kind, seed in variants:
            poses, median_px = residual_scene(scene, consistent, scale, kind, seed)
            folder = kind.replace(" - ", "_minus_").replace(" x ", "_x_").replace(" ", "_")
            out = args.output / f"{folder}_{scale:g}" / (f"seed{seed}" if seed is not None else "")
            res = run_variant(scene, gt, poses, args.identities, out)
            row = {"residuals": kind, "scale": scale, "seed": seed, "median_px": round(scale * median_px, 2), **res}
            rows.append(row)

            def fmt(k, digits=3):
                v = res.get(k)
                return "-" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))

            pos = res.get("position_rel_max")
            print(f"| {kind} | {scale:g} | {'-' if seed is None else seed} | {scale * median_px:.1f} | "
                  f"{res.get('registered')} | {fmt('rotation_deg_max')} | {fmt('rotation_deg_median')} | "
                  f"{'-' if pos is None else f'{100 * pos:.2f}%'} |", flush=True)
    (args.output / "eval_2d_limit.json").write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
