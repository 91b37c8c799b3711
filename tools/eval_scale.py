#!/usr/bin/env python
"""How far the anthropometric priors put the metric scale, over many synthetic scenes.

    .venv/bin/python tools/eval_scale.py -o /tmp/scale --preset default --seeds 10

For each seed the tool synthesises the preset, runs `pme-sfm run` (PME matching, reconstruction
with the default scale: statures from the legs, median person 1.75 m), reconstructs again with the
paper's rule (median lower leg = 0.43 m) and with the scene people's true median lower leg (the
reconstruction's own share of the error), and prints the scale errors per seed. The summary rows
give the median absolute error and how many seeds are within 3%.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

import pme_sfm  # noqa: E402,F401  (before pycolmap: see pme_sfm/__init__.py)
from pme_sfm import pipeline  # noqa: E402
from pme_sfm.evaluation.ground_truth import evaluate, gt_lower_leg_m  # noqa: E402
from pme_sfm.reconstruction import reconstruct  # noqa: E402
from pme_sfm.synth.synthesize import main as synthesize  # noqa: E402

logger = logging.getLogger("eval_scale")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-o", "--output", type=Path, required=True, help="work folder (scenes and results)")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1")
    ap.add_argument("--frames", type=int, default=None, help="frames per scene (default: the preset's)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname).1s %(name)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2
    stature = reconstruct.default_conf["stature_m"]
    prior_leg = 0.43
    rows = []
    for seed in range(args.seeds):
        overrides = {"seed": seed, **({"num_frames": args.frames} if args.frames else {})}
        scene = synthesize(args.output / f"seed{seed}" / "scene", preset=args.preset, overrides=overrides,
                           overwrite=True)
        out = args.output / f"seed{seed}" / "result"
        pipeline.main(scene, out, {"overwrite": True, "overlays": False})
        true_leg = gt_lower_leg_m(scene)
        errors = [evaluate(scene, out).get("scale_error_rel", np.nan)]
        for name, leg in (("lower_leg_prior", prior_leg), ("true_lower_leg", true_leg)):
            reconstruct.main(scene, out / "identities.jsonl", out.with_name(name), {"lower_leg_m": leg})
            errors.append(evaluate(scene, out.with_name(name)).get("scale_error_rel", np.nan))
        rows.append((seed, true_leg, *errors))
        logger.warning("seed %d: true lower leg %.3f m, scale errors %s", seed, true_leg,
                       ", ".join(f"{100 * e:.2f}%" for e in errors))
    print(f"| seed | people's median lower leg (m) | default: statures from legs, {stature} m | "
          f"paper's rule: lower leg {prior_leg} m | lower leg = true median |")
    print("|---|---|---|---|---|")
    for seed, leg, *errors in rows:
        print(f"| {seed} | {leg:.3f} | " + " | ".join(f"{100 * e:.2f}%" for e in errors) + " |")
    cols = [np.abs([r[k] for r in rows]) for k in (2, 3, 4)]
    print("| median of abs | - | " + " | ".join(f"{100 * np.nanmedian(c):.2f}%" for c in cols) + " |")
    print("| within 3% | - | " + " | ".join(f"{(c <= 0.03).sum()}/{len(c)}" for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
