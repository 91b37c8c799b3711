#!/usr/bin/env python
"""What the 2D models tell us, each signal alone against the defaults, on real scenes.

Reconstructs each scene once per variant from the same detections and identities (the matching is
not re-run: the reconstruct-stage signals do not change it) and prints one markdown table, signal x
scene: cameras registered, largest / median rotation error, largest position error (relative to the
camera spread), PCP (Shelf), and the matching's consistency with the calibration (tools/eval_real.py).

    .venv/bin/python tools/eval_real.py -o /tmp/joints/real            # detections + identities, once
    .venv/bin/python tools/eval_reconstruction.py /tmp/joints/shelf /tmp/joints/shelf_base --run-pipeline
    .venv/bin/python tools/eval_joints2d.py -o /tmp/joints/variants \\
        --scene pose2sim=/tmp/joints/real/pose2sim/scene,/tmp/joints/real/pose2sim/result/identities.jsonl \\
        --scene pizza=/tmp/joints/real/pizza/scene,/tmp/joints/real/pizza/result/identities.jsonl \\
        --scene shelf=/tmp/joints/shelf,/tmp/joints/shelf_base/identities.jsonl

``--variants`` picks rows of VARIANTS (default: all); ``--label`` names the rows of a run on other
detections (e.g. those of ``eval_real.py --detect-config '{"max_joint_outside_box": 0.25}'``).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
sys.path.insert(0, str(Path(__file__).resolve().parent))

logger = logging.getLogger("eval_joints2d")

# reconstruct options of each variant; "default" is today's defaults
VARIANTS = {
    "default": {},
    "min_score 0.5": {"min_score": 0.5},
    "fix_2d_flips": {"fix_2d_flips": True},
    "smooth_2d_frames 5": {"smooth_2d_frames": 5},
}


def run_variant(name: str, scene_dir: Path, identities: Path, out: Path, config: dict,
                tolerance_px: float = 25.0) -> dict:
    """Reconstruct one scene with ``config`` into ``out`` -> its figures (NaN rows on failure)."""
    from eval_real import match_consistency, summarize_consistency

    from pme_sfm.errors import ReconstructionError
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.reconstruction import reconstruct
    from pme_sfm.scene import load_scene, read_gt, read_identities

    try:
        reconstruct.main(scene_dir, identities, out, {**config, "overwrite": True})
    except ReconstructionError as e:
        logger.warning("%s %s: %s", name, config, e)
        return {"registered": "failed"}
    fig = evaluate(scene_dir, out)
    scene, gt = load_scene(scene_dir), read_gt(scene_dir)
    if gt.joint_layout != "SHELF15":  # Shelf's matching is scored by eval_matching.py instead
        fig["consistency"] = summarize_consistency(
            match_consistency(scene, read_identities(identities), gt.cam_from_world), tolerance_px)
    report = json.loads((out / "report.json").read_text())
    fig["skeletons"] = report.get("skeletons", {})
    return fig


def _cell(fig: dict) -> list[str]:
    if "rotation_deg_max" not in fig:
        return [fig.get("registered", "-")] + ["-"] * 5
    cons = fig.get("consistency")
    return [fig["registered"], f"{fig['rotation_deg_max']:.3f}", f"{fig['rotation_deg_median']:.3f}",
            f"{fig['position_m_max']:.4f} ({fig['position_rel_max']:.2%})",
            f"{fig['pcp']:.1f}" if fig.get("pcp") is not None else "-",
            f"{cons['consistent_frac']:.1%} of {cons['matched_views']}" if cons else "-"]


def format_table(results: dict[tuple[str, str], dict]) -> str:
    lines = ["| signal | scene | registered | rotation_deg_max | rotation_deg_median | position_m_max (rel) | pcp "
             "| consistent matched views |", "|---|---|---|---|---|---|---|---|"]
    for (variant, scene), fig in results.items():
        lines.append(f"| {variant} | {scene} | " + " | ".join(_cell(fig)) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", type=Path, required=True, help="work folder (one result per variant)")
    ap.add_argument("--scene", action="append", required=True, metavar="NAME=SCENE,IDENTITIES",
                    help="a scene folder and its identities.jsonl (repeat)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma-separated of {list(VARIANTS)}")
    ap.add_argument("--label", default=None, help="row label instead of the variant's name")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON too")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    import pme_sfm  # noqa: F401  (before pycolmap)
    import pycolmap

    pycolmap.logging.minloglevel = 2
    unknown = [v for v in args.variants.split(",") if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; expected some of {list(VARIANTS)}")
    results = {}
    for variant in args.variants.split(","):
        for spec in args.scene:
            name, _, paths = spec.partition("=")
            scene_dir, _, identities = paths.partition(",")
            out = args.output / f"{name}_{variant.replace(' ', '_')}"
            results[(args.label or variant, name)] = run_variant(name, Path(scene_dir), Path(identities), out,
                                                                 VARIANTS[variant])
    print(format_table(results))
    if args.json:
        print(json.dumps({f"{v} / {s}": r for (v, s), r in results.items()}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
