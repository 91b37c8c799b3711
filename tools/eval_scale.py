#!/usr/bin/env python
"""How far the lower-leg prior puts the metric scale, over many synthetic scenes.

    .venv/bin/python tools/eval_scale.py -o /tmp/scale --preset default --seeds 10

For each seed the tool synthesises the preset, runs `pme-sfm run` (PME matching, reconstruction
with the default lower-leg prior), and prints per seed: the scene people's true median lower leg,
the scale error with the prior, and the error with the true median (the reconstruction's own
share). The summary row gives the median absolute error and how many seeds are within 3%.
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
from pme_sfm.evaluation import evaluate, gt_lower_leg_m  # noqa: E402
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
    prior = reconstruct.default_conf["lower_leg_m"]
    rows = []
    for seed in range(args.seeds):
        overrides = {"seed": seed, **({"num_frames": args.frames} if args.frames else {})}
        scene = synthesize(args.output / f"seed{seed}" / "scene", preset=args.preset, overrides=overrides,
                           overwrite=True)
        out = args.output / f"seed{seed}" / "result"
        pipeline.main(scene, out, {"overwrite": True, "overlays": False})
        true_leg = gt_lower_leg_m(scene)
        with_prior = evaluate(scene, out)["scale_error_rel"]
        out_true = args.output / f"seed{seed}" / "result_true_leg"
        reconstruct.main(scene, out / "identities.jsonl", out_true, {"lower_leg_m": true_leg})
        with_true = evaluate(scene, out_true)["scale_error_rel"]
        rows.append((seed, true_leg, with_prior, with_true))
        logger.warning("seed %d: true lower leg %.3f m, scale error %.2f%% (prior), %.2f%% (true leg)",
                       seed, true_leg, 100 * with_prior, 100 * with_true)
    print(f"| seed | people's median lower leg (m) | scale error, prior {prior} m | scale error, true median |")
    print("|---|---|---|---|")
    for seed, leg, a, b in rows:
        print(f"| {seed} | {leg:.3f} | {100 * a:.2f}% | {100 * b:.2f}% |")
    a = np.abs([r[2] for r in rows])
    b = np.abs([r[3] for r in rows])
    print(f"| median of abs | - | {100 * np.median(a):.2f}% | {100 * np.median(b):.2f}% |")
    print(f"| within 3% | - | {(a <= 0.03).sum()}/{len(a)} | {(b <= 0.03).sum()}/{len(b)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
