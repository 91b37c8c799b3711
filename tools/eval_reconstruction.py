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


from pme_sfm.evaluation import evaluate, format_table
from pme_sfm.scene import read_gt

logger = logging.getLogger("eval_reconstruction")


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
    print(format_table(rows))
    if args.json:
        print(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
