#!/usr/bin/env python
"""Compare a `pme-sfm reconstruct` output folder with the scene's ground truth.

    python tools/eval_reconstruction.py SCENE OUT                 # evaluate OUT
    python tools/eval_reconstruction.py SCENE OUT --run           # reconstruct into OUT first
    python tools/eval_reconstruction.py SCENE OUT --run-pipeline  # match (PME, no GT) + reconstruct into OUT
    python tools/eval_reconstruction.py SCENE OUT --fixed-gt      # also reconstruct with the cameras fixed
                                                                  # to SCENE/gt/cameras.json (paper protocol)
    python tools/eval_reconstruction.py SCENE OUT --scale-variants --limbs

Prints a markdown table: cameras registered, camera rotation / position errors after a similarity
alignment (est -> GT, fitted on the camera centres), relative scale error of the metric output,
MPJPE (COCO-17 GT, after that alignment), PCP with the Shelf/Campus protocol (SHELF15 GT), stage
times. ``--limbs`` adds the PCP per actor and limb. ``--scale-variants`` adds runs whose metric scale
comes from the GT people's median lower leg (a prior that knows the people) and from the GT distance
of two cameras (``--camera-distance``), to separate the population prior's error from the
reconstruction's. Estimated person ids are mapped to GT ids by a minimum-cost assignment.
Identities for --run / --fixed-gt / variants: --identities, else OUT/identities.jsonl (after
--run-pipeline or a `pme-sfm run`), else SCENE/identities.jsonl, else SCENE/gt/identities.jsonl.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from pme_sfm.evaluation.ground_truth import evaluate, format_limb_table, format_table, gt_lower_leg_m
from pme_sfm.scene import read_gt

logger = logging.getLogger("eval_reconstruction")


def _identities(args) -> Path:
    if args.identities is not None:
        return args.identities
    for path in (args.out / "identities.jsonl", args.scene / "identities.jsonl",
                 args.scene / "gt" / "identities.jsonl"):
        if path.is_file():
            return path
    raise SystemExit(f"no identities: give --identities, or run `pme-sfm run {args.scene} -o {args.out}` first")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--run", action="store_true", help="run `reconstruct` into OUT first")
    ap.add_argument("--run-pipeline", action="store_true",
                    help="run `pme-sfm run` (PME matching + reconstruct, no GT identities) into OUT first")
    ap.add_argument("--fixed-gt", action="store_true",
                    help="also reconstruct into OUT_fixed with the cameras fixed to the GT calibration")
    ap.add_argument("--scale-variants", action="store_true",
                    help="also reconstruct into OUT_gtleg (lower_leg_m = GT median) and OUT_camdist "
                         "(scale from the GT distance of --camera-distance)")
    ap.add_argument("--camera-distance", nargs=2, metavar=("CAM_A", "CAM_B"), default=None,
                    help="cameras for the camera-distance variant (default: the first two GT cameras)")
    ap.add_argument("--identities", type=Path, default=None, help="identities.jsonl (see above)")
    ap.add_argument("--config", type=json.loads, default={}, help="reconstruct options as JSON")
    ap.add_argument("--limbs", action="store_true", help="print the PCP per actor and limb too")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON too")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname).1s %(name)s: %(message)s")
    import pycolmap

    pycolmap.logging.minloglevel = 2
    from pme_sfm.reconstruction import reconstruct

    rows = {}
    if args.run_pipeline:
        from pme_sfm import pipeline

        pipeline.main(args.scene, args.out, {"overwrite": True, "reconstruct": dict(args.config),
                                             "overlays": False})
    elif args.run:
        reconstruct.main(args.scene, _identities(args), args.out, args.config)
    rows["estimated cameras"] = evaluate(args.scene, args.out)
    gt = read_gt(args.scene)
    if args.scale_variants:
        leg = gt_lower_leg_m(args.scene)
        out_leg = args.out.with_name(args.out.name + "_gtleg")
        reconstruct.main(args.scene, _identities(args), out_leg, {**args.config, "lower_leg_m": leg})
        rows[f"lower leg = GT median {leg:.3f} m"] = evaluate(args.scene, out_leg)
        import numpy as np

        a, b = args.camera_distance or sorted(gt.cam_from_world)[:2]
        centre = {c: -gt.cam_from_world[c][0].T @ gt.cam_from_world[c][1] for c in (a, b)}
        metres = float(np.linalg.norm(centre[a] - centre[b]))
        out_cd = args.out.with_name(args.out.name + "_camdist")
        reconstruct.main(args.scene, _identities(args), out_cd, {**args.config, "camera_distance": [a, b, metres]})
        rows[f"camera distance {a}-{b} = {metres:.3f} m"] = evaluate(args.scene, out_cd)
    if args.fixed_gt:
        fixed = {n: [R.tolist(), t.tolist()] for n, (R, t) in gt.cam_from_world.items()}
        out_fixed = args.out.with_name(args.out.name + "_fixed")
        reconstruct.main(args.scene, _identities(args), out_fixed, {**args.config, "fixed_cam_from_world": fixed})
        rows["cameras fixed to GT"] = evaluate(args.scene, out_fixed)
    print(format_table(rows))
    if args.limbs:
        print()
        print(format_limb_table(rows))
    if args.json:
        print(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
