#!/usr/bin/env python
"""The pose backends' crop scale against a calibration, on pizza's hand-labelled people.

    .venv/bin/python tools/eval_pose_crops.py                                    # movenet, movenet_thunder
    .venv/bin/python tools/eval_pose_crops.py --pose movenet_thunder --crop-scales 1.0 1.1 1.25

Each backend runs on the five real pizza views with the labelled person boxes (pme_sfm.datasets.pizza:
PERSON_BOXES, the same person named in every view), so neither the detector nor the matching plays a part.
Each confident body joint (score >= --min-score) seen in at least 3 views is triangulated with the Panoptic
calibration from its other views and reprojected into its own (leave one out). Prints a markdown table per
backend and crop scale: confident joint views, the median error and the share within --within-px.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

REPO = Path(__file__).resolve().parents[1]
SHARED_ENV = "PME_SFM_SHARED"


def labelled_views(estimator, images: dict) -> dict:
    """{camera: {person: [17 x 3]}} from one pose backend on the labelled boxes of every view."""
    from pme_sfm.datasets.pizza import PERSON_BOXES

    views = {}
    for view, boxes in PERSON_BOXES.items():
        arr = np.array([(*b, 1.0) for b in boxes.values()], np.float32)
        views[f"view_{view}"] = dict(zip(boxes, estimator(images[view], arr)))
    return views


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    shared = Path(os.environ.get(SHARED_ENV) or REPO.parent / "shared")
    ap.add_argument("--data", type=Path, default=shared / "data" / "panoptic_pizza")
    ap.add_argument("--models-dir", type=Path, default=shared / "models")
    ap.add_argument("--pose", nargs="+", default=["movenet", "movenet_thunder"])
    ap.add_argument("--crop-scales", type=float, nargs="+", default=[1.0, 1.1, 1.15, 1.2, 1.25, 1.3, 1.4])
    ap.add_argument("--min-score", type=float, default=0.3)
    ap.add_argument("--within-px", type=float, default=15.0)
    args = ap.parse_args(argv)
    import cv2

    from pme_sfm import plugins
    from pme_sfm.datasets.convert import main as convert
    from pme_sfm.evaluation.camera_metrics import leave_one_out_reprojection_px
    from pme_sfm.scene import read_gt
    from pme_sfm.scene.cameras import read_cameras
    from pme_sfm.skeleton import BODY_JOINTS

    with tempfile.TemporaryDirectory() as tmp:
        scene_dir = convert("pizza", args.data, Path(tmp) / "scene", {})
        cameras, gt = read_cameras(scene_dir / "cameras.json"), read_gt(scene_dir)
    images = {v: cv2.imread(str(args.data / f"view_{v}.jpg")) for v in range(5)}
    print(f"| pose | crop_scale | joint views (score >= {args.min_score:g}) | median px | "
          f"within {args.within_px:g} px |\n|---|---|---|---|---|")
    for pose in args.pose:
        for scale in args.crop_scales:
            estimator = plugins.create("pose", pose, {"crop_scale": scale}, models_dir=args.models_dir,
                                       num_threads=1)
            err = leave_one_out_reprojection_px(labelled_views(estimator, images), cameras,
                                                gt.cam_from_world, args.min_score, BODY_JOINTS)
            print(f"| {pose} | {scale:g} | {len(err)} | {np.median(err):.1f} | {np.mean(err <= args.within_px):.1%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
