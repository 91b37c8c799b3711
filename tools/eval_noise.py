#!/usr/bin/env python
"""The PME paper's Table 6 (robustness to 2D detection noise) on our whole pipeline, on Shelf.

    .venv/bin/python tools/eval_noise.py -o /tmp/noise                      # N = 0,2,4,6,10,20, 3 seeds
    .venv/bin/python tools/eval_noise.py -o /tmp/noise --levels 0,2 --seeds 1 --frames 60   # quick
    .venv/bin/python tools/eval_noise.py -o /tmp/noise --fixed-gt           # + cameras fixed to the GT

Shelf (``../shared/data/shelf``, the released OpenPose detections) is converted once into
OUT/shelf. For every level N and seed, every detected joint of every view is moved to a position
drawn uniformly from an N x N pixel square centred on it (``pme_sfm.synth.perturb.square_noise``,
the paper's protocol); the noisy scene (OUT/n<N>_s<seed>/scene) goes through `pme-sfm run`'s
pipeline with the cameras estimated (the paper fixes them to the GT; ``--fixed-gt`` also runs
that, reusing the run's matching). Per run: cameras registered, the largest camera rotation error
(after a similarity alignment to the GT), PCP per actor and average (MVPose head rule), and the
matching's pairwise F-score per frame against the GT identities (the matching stage's share of a
loss, apart from the reconstruction's). The summary gives the medians over the seeds, the drop
from N = 0, and the paper's Shelf figures (HigherHRNet detections, GT cameras) with their drop.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

logger = logging.getLogger("eval_noise")

REPO = Path(__file__).resolve().parents[1]
# PME paper, Table 6, Shelf, PCP of actors 1-3 (N x N noise; 0 = no extra noise).
PAPER_SHELF = {0: (99.6, 95.2, 98.5), 2: (99.6, 95.2, 98.5), 4: (99.6, 93.6, 97.8),
               6: (96.2, 88.5, 95.7), 10: (88.0, 81.4, 94.1), 20: (76.3, 58.6, 82.0)}
ACTORS = (0, 1, 2)


def noisy_scene(base, gt, size_px: float, seed: int, out: Path, frames: list[int]) -> Path:
    """Write ``out``: the scene ``base`` (its first ``frames``) with square noise on every joint."""
    from pme_sfm.scene import PoseFrame, write_scene
    from pme_sfm.synth.perturb import square_noise

    rng = np.random.default_rng([int(round(size_px * 1000)), seed])
    keep = set(frames)
    poses = {cam: {f: PoseFrame(square_noise(pf.keypoints, size_px, rng), pf.features)
                   for f, pf in sorted(per_cam.items()) if f in keep}
             for cam, per_cam in sorted(base.poses.items())}
    gt.joints3d = {f: p for f, p in gt.joints3d.items() if f in keep}
    gt.identities = {k: v for k, v in gt.identities.items() if k[1] in keep}
    return write_scene(out, base.cameras, poses, gt, overwrite=True)


def matching_f_score(identities: dict, gt_identities: dict) -> float:
    """Pairwise F-score of the matching per frame (pooled), GT non-people left out."""
    from pme_sfm.evaluation.metrics import pooled_clustering_scores

    per_frame: dict[int, tuple[list, list]] = {}
    for (cam, f), truth in gt_identities.items():
        pred = identities.get((cam, f), np.full(len(truth), -1))
        per_frame.setdefault(f, ([], []))[0].extend(pred)
        per_frame[f][1].extend(truth)
    frames = [(np.array(p, int), np.array(t, int)) for p, t in per_frame.values()]
    return float(pooled_clustering_scores(frames)["f_score"])


def figures(scene: Path, out: Path) -> dict:
    """The table's figures of one reconstruction OUT of SCENE."""
    from pme_sfm.evaluation.ground_truth import evaluate

    res = evaluate(scene, out)
    per_actor = res.get("pcp_per_actor", {})
    return {"registered": res["registered"], "missing": res.get("missing", []),
            "rotation_deg_max": res.get("rotation_deg_max", float("nan")),
            "pcp": [float(per_actor.get(a, float("nan"))) for a in ACTORS],
            "pcp_avg": float(res.get("pcp", float("nan")))}


def run_one(scene: Path, out: Path, fixed_gt: bool, reuse: bool = False) -> dict:
    """The whole pipeline on SCENE into OUT (cameras estimated), and its figures; ``reuse``: evaluate
    the outputs already in OUT (and OUT_fixed) instead of running again."""
    from pme_sfm import pipeline
    from pme_sfm.scene import read_gt, read_identities

    out_fixed = out.with_name(out.name + "_fixed")
    if not (reuse and (out / "report.json").is_file()):
        pipeline.main(scene, out, {"overwrite": True, "overlays": False})
    row = figures(scene, out)
    gt = read_gt(scene)
    row["matching_f"] = matching_f_score(read_identities(out / "identities.jsonl"), gt.identities)
    if fixed_gt:
        from pme_sfm.reconstruction import reconstruct

        fixed = {n: [R.tolist(), t.tolist()] for n, (R, t) in gt.cam_from_world.items()}
        if not (reuse and (out_fixed / "report.json").is_file()):
            reconstruct.main(scene, out / "identities.jsonl", out_fixed,
                             {"fixed_cam_from_world": fixed, "overwrite": True})
        row["pcp_avg_gt_cameras"] = figures(scene, out_fixed)["pcp_avg"]
    return row


def _registered(rows: list[dict]) -> str:
    """The worst count over the seeds, as 'k/n'."""
    return min((r["registered"] for r in rows), key=lambda s: int(s.split("/")[0]))


def _median(values) -> float:
    """Median of the finite values (NaN when there are none: an actor absent, a failed run)."""
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if len(values) else float("nan")


def summarise(runs: dict[float, list[dict]]) -> list[dict]:
    """Medians over seeds per level, drops from the lowest level, the paper's figures beside."""
    levels = sorted(runs)
    med = {n: {"pcp": [_median([r["pcp"][a] for r in runs[n]]) for a in range(len(ACTORS))],
               **{k: _median([r.get(k, np.nan) for r in runs[n]])
                  for k in ("rotation_deg_max", "matching_f", "pcp_avg_gt_cameras")},
               "registered": _registered(runs[n])}
           for n in levels}
    for m in med.values():  # the average of the actors' medians, as the paper's average is of its actors
        m["pcp_avg"] = _median([]) if not np.isfinite(m["pcp"]).any() else float(np.nanmean(m["pcp"]))
    base = med[levels[0]]
    out = []
    for n in levels:
        row = {"level": n, "seeds": len(runs[n]), **med[n]}
        row["drop"] = [b - m for b, m in zip(base["pcp"] + [base["pcp_avg"]], med[n]["pcp"] + [med[n]["pcp_avg"]])]
        paper = PAPER_SHELF.get(int(n)) if float(n).is_integer() else None
        if paper is not None and levels[0] in PAPER_SHELF:
            p0 = PAPER_SHELF[int(levels[0])]
            row["paper"] = list(paper) + [float(np.mean(paper))]
            row["paper_drop"] = [a - b for a, b in zip(list(p0) + [float(np.mean(p0))], row["paper"])]
            # At the paper's precision (0.1); actors absent from the frames evaluated (quick runs) have no drop to compare.
            row["drop_within_paper"] = all(round(d, 1) <= round(p, 1) for d, p in zip(row["drop"], row["paper_drop"])
                                           if np.isfinite(d))
        out.append(row)
    return out


def _f(v, fmt="{:.1f}") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    text = fmt.format(v)
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text  # no "-0.0"


def format_runs(runs: dict[float, list[dict]]) -> str:
    lines = ["| N | seed | registered | rotation_deg_max | A1 | A2 | A3 | average | matching F | average, GT cameras |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for n in sorted(runs):
        for r in runs[n]:
            lines.append(f"| {n:g} | {r['seed']} | {r['registered']} | {_f(r['rotation_deg_max'], '{:.3f}')} | "
                         + " | ".join(_f(v) for v in r["pcp"]) + f" | {_f(r['pcp_avg'])} | "
                         f"{_f(r['matching_f'], '{:.3f}')} | {_f(r.get('pcp_avg_gt_cameras'))} |")
    return "\n".join(lines)


def format_summary(rows: list[dict]) -> str:
    lines = ["| N x N | registered (worst seed) | rotation_deg_max | ours A1 / A2 / A3 / avg | ours drop A1 / A2 / A3 / avg "
             "| paper A1 / A2 / A3 / avg | paper drop A1 / A2 / A3 / avg | drop <= paper's | matching F "
             "| ours avg, GT cameras |", "|---" * 10 + "|"]
    for r in rows:
        paper = r.get("paper")
        lines.append(
            f"| {r['level']:g} | {r['registered']} | {_f(r['rotation_deg_max'], '{:.3f}')} | "
            + " / ".join(_f(v) for v in r["pcp"] + [r["pcp_avg"]]) + " | "
            + " / ".join(_f(v) for v in r["drop"]) + " | "
            + (" / ".join(_f(v) for v in paper) if paper else "-") + " | "
            + (" / ".join(_f(v) for v in r["paper_drop"]) if paper else "-") + " | "
            + ({True: "yes", False: "no"}[r["drop_within_paper"]] if paper else "-") + " | "
            + f"{_f(r['matching_f'], '{:.3f}')} | {_f(r['pcp_avg_gt_cameras'])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", type=Path, required=True, help="work folder (scenes and runs)")
    ap.add_argument("--shelf", type=Path, default=REPO.parent / "shared" / "data" / "shelf",
                    help="Shelf source folder (default ../shared/data/shelf)")
    ap.add_argument("--levels", default="0,2,4,6,10,20", help="square sides N in pixels, comma-separated")
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds per level (0..SEEDS-1)")
    ap.add_argument("--frames", type=int, default=None, help="only the first FRAMES frames (quick runs)")
    ap.add_argument("--fixed-gt", action="store_true", help="also reconstruct with the cameras fixed to the GT")
    ap.add_argument("--reuse", action="store_true",
                    help="evaluate the runs already in OUT instead of running them again (same seeds: same noise)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON too (also in OUT/noise.json)")
    args = ap.parse_args(argv)
    levels = [float(v) for v in args.levels.split(",")]
    if not levels or any(not np.isfinite(v) or v < 0 for v in levels) or args.seeds < 1:
        ap.error("--levels: square sides >= 0 pixels; --seeds >= 1")
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    import pme_sfm  # noqa: F401  (pycolmap after pme_sfm)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    from pme_sfm.datasets import convert
    from pme_sfm.scene import load_scene, read_gt

    base_dir = args.output / "shelf"
    if not (base_dir / "cameras.json").is_file():
        convert.main("shelf", args.shelf, base_dir, overwrite=True)
    base = load_scene(base_dir)
    frames = base.frames[:args.frames] if args.frames else base.frames
    runs: dict[float, list[dict]] = {}
    for n in sorted(levels):
        for seed in range(args.seeds):
            work = args.output / f"n{n:g}_s{seed}"
            scene = work / "scene"
            if not (args.reuse and (scene / "cameras.json").is_file()):
                noisy_scene(base, read_gt(base_dir), n, seed, scene, frames)
            logger.info("N = %g, seed %d: %s", n, seed, work)
            runs.setdefault(n, []).append({"seed": seed, **run_one(scene, work / "result", args.fixed_gt, args.reuse)})
    rows = summarise(runs)
    from pme_sfm.atomic import write_json

    write_json(args.output / "noise.json", {"runs": {f"{n:g}": r for n, r in runs.items()}, "summary": rows})
    print(format_runs(runs))
    print()
    print(format_summary(rows))
    if args.json:
        print((args.output / "noise.json").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
