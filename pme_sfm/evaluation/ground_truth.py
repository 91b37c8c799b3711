"""Evaluation of a reconstruction output folder against a scene's ground truth (SCENE/gt/).

Used by `pme-sfm demo` and `tools/eval_reconstruction.py`. Estimated person ids are mapped to GT
ids by a minimum-cost assignment of mean joint errors over shared frames.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.geometry import image_cam_from_world
from pme_sfm.evaluation.metrics import PCP_LIMB_NAMES, camera_errors, mpjpe, pcp
from pme_sfm.scene import read_gt, read_skeletons
from pme_sfm.skeleton import BODY_JOINTS, COCO17_JOINTS, LAYOUTS

logger = logging.getLogger(__name__)


def model_cam_from_world(model) -> dict:
    """{image name: (R [3 x 3], t [3])} world->camera of the registered images of a COLMAP model
    (a pycolmap.Reconstruction or its folder)."""
    import pycolmap

    rec = model if isinstance(model, pycolmap.Reconstruction) else pycolmap.Reconstruction(str(model))
    return {img.name: image_cam_from_world(img) for img in rec.images.values() if img.has_pose}


def read_cam_from_world(out: Path) -> dict:
    """Camera poses of a pme-sfm output folder (OUT/sparse/0)."""
    return model_cam_from_world(Path(out) / "sparse" / "0")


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
    """Figures of a reconstruction OUT against SCENE/gt: camera errors after a similarity
    alignment (fitted on the camera centres), scale error, MPJPE (COCO-17 GT) or PCP (SHELF15 GT)."""
    scene, out = Path(scene), Path(out)
    gt = read_gt(scene)
    if gt is None or not gt.cam_from_world:
        raise InputError(f"{scene}/gt/cameras.json: no ground truth to compare with")
    report = json.loads((out / "report.json").read_text())
    est = read_cam_from_world(out)
    shared = sorted(set(est) & set(gt.cam_from_world))
    if len(shared) < 3:
        # A similarity needs three camera centres: say what registered, nothing more to compare.
        logger.warning("%s: only %s registered (and in the GT); at least 3 are needed to align with the GT",
                       out, shared)
        return {"registered": f"{len(shared)}/{len(gt.cam_from_world)}",
                "missing": sorted(set(gt.cam_from_world) - set(est)),
                "reprojection_px": report.get("mean_reprojection_error_px"),
                "points3D": report.get("num_points3D"), "mapper": report.get("mapper"),
                "reconstruct_s": round(sum(report.get("timings_s", {}).values()), 2)}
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
    matching = out / "matching.json"
    if matching.is_file():
        timing = json.loads(matching.read_text()).get("timing", {})
        if "total_s" in timing:
            res["match_s"] = round(float(timing["total_s"]), 2)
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
            body = list(BODY_JOINTS)
            res["mpjpe_body_mm"] = 1000 * mpjpe(np.stack(pred)[:, body], np.stack(truth)[:, body])
        r = pcp(aligned, gt.joints3d, actors=sorted(ids.values()))
        res["pcp"] = r["average"]
        res["pcp_per_limb"] = {k: round(float(v), 1) for k, v in r["per_limb"].items()}
    elif gt.joint_layout == "SHELF15" and gt.joints3d:
        actors = tuple(gt.info.get("evaluated_actors", (0, 1, 2)))
        r = pcp(aligned, gt.joints3d, actors=actors)
        res["pcp"] = r["average"]
        # Published Shelf evaluations build the head two ways from COCO-17 joints; report both.
        res["pcp_voxelpose_head"] = pcp(aligned, gt.joints3d, actors=actors, head_rule="voxelpose")["average"]
        res["pcp_per_actor"] = {int(k): round(float(v), 1) for k, v in r["per_actor"].items()}
        res["pcp_per_limb"] = {k: round(float(v), 1) for k, v in r["per_limb"].items()}
    return res


def gt_lower_leg_m(scene: Path) -> float:
    """Median knee-ankle length of the GT people (COCO17 or SHELF15 GT), metres: the scale prior
    that knows the people, for separating the prior's error from the reconstruction's."""
    gt = read_gt(Path(scene))
    names = COCO17_JOINTS if gt.joint_layout == "COCO17" else LAYOUTS[gt.joint_layout]
    legs = [(names.index(f"{s}_knee"), names.index(f"{s}_ankle")) for s in ("l", "r")]
    lengths = [np.linalg.norm(np.asarray(j)[k] - np.asarray(j)[a])
               for people in gt.joints3d.values() for j in people.values() for k, a in legs]
    lengths = np.asarray(lengths, float)
    lengths = lengths[np.isfinite(lengths)]
    if not len(lengths):
        raise InputError(f"{scene}/gt/joints3d.jsonl: no GT knee-ankle pairs")
    return float(np.median(lengths))


def format_limb_table(rows: dict[str, dict]) -> str:
    """Markdown table of the PCP per limb (and per actor on Shelf), one row per run."""
    actors = sorted({a for r in rows.values() for a in r.get("pcp_per_actor", {})})
    cols = [f"actor {a}" for a in actors] + list(PCP_LIMB_NAMES)
    lines = ["| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        vals = [r.get("pcp_per_actor", {}).get(a) for a in actors] + \
               [r.get("pcp_per_limb", {}).get(n) for n in PCP_LIMB_NAMES]
        lines.append(f"| {name} | " + " | ".join("-" if v is None else f"{v:.1f}" for v in vals) + " |")
    return "\n".join(lines)


def format_table(rows: dict[str, dict]) -> str:
    """Markdown table, one row per evaluated run."""
    cols = ["registered", "rotation_deg_max", "position_m_max", "position_rel_max", "scale_error_rel",
            "mpjpe_mm", "pcp", "pcp_voxelpose_head", "reprojection_px", "points3D", "match_s",
            "reconstruct_s"]
    fmt = {"rotation_deg_max": "{:.3f}", "position_m_max": "{:.4f}", "position_rel_max": "{:.2%}",
           "scale_error_rel": "{:.2%}", "mpjpe_mm": "{:.1f}", "pcp": "{:.1f}", "pcp_voxelpose_head": "{:.1f}", "reprojection_px": "{:.2f}"}
    lines = ["| run | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for name, r in rows.items():
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append("-" if v is None or (isinstance(v, float) and not np.isfinite(v))
                         else fmt.get(c, "{}").format(v))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
