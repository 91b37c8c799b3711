"""Stage `pme-sfm convert DATASET SRC OUT`: a real dataset's files -> a scene folder.

| dataset  | source folder (../shared/data/...) | scene gets                                        |
|----------|------------------------------------|---------------------------------------------------|
| shelf    | shelf                              | 5 PINHOLE cams, BODY_25 poses (301 frames), gt/   |
| panoptic | panoptic/160906_band1              | N HD cams (OPENCV), projected GT poses, gt/       |
| pizza    | panoptic_pizza                     | 5 FULL_OPENCV cams, images, gt/cameras.json       |
| pose2sim | pose2sim_single                    | 4 OPENCV cams, videos, gt/cameras.json            |

Each dataset module has a ``default_conf``; ``config`` overrides its keys, and a key the
dataset does not know is an error.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Callable

from pme_sfm.atomic import check_output_dir
from pme_sfm.datasets import panoptic, pizza, pose2sim, shelf
from pme_sfm.errors import InputError
from pme_sfm.options import merge_options

logger = logging.getLogger(__name__)

# name -> (convert function, default_conf)
CONVERTERS: dict[str, tuple[Callable[..., Path], dict]] = {
    "shelf": (shelf.convert, shelf.default_conf),
    "panoptic": (panoptic.convert, panoptic.default_conf),
    "pizza": (pizza.convert, pizza.default_conf),
    "pose2sim": (pose2sim.convert, pose2sim.default_conf),
}

# CLI flag (dest) -> config key, and which datasets take it (for --help).
_OPTIONS = {
    "cameras": "panoptic",
    "num_cameras": "panoptic",
    "noise_px": "panoptic",
    "seed": "panoptic",
    "min_confidence": "panoptic",
    "min_visible_joints": "panoptic",
    "camera_model": "panoptic, pizza",
    "media": "pose2sim",
    "binning_factor": "pose2sim",
    "max_median_error_frac": "shelf",
    "min_common_joints": "shelf",
}


def main(dataset: str, src: str | Path, out_dir: str | Path, config: dict | None = None,
         overwrite: bool = False) -> Path:
    """Convert dataset ``dataset`` from folder ``src`` into the scene folder ``out_dir``."""
    if dataset not in CONVERTERS:
        raise InputError(f"unknown dataset {dataset!r}; known: {list(CONVERTERS)}")
    convert, dataset_conf = CONVERTERS[dataset]
    module = sys.modules[convert.__module__]
    merge_options(config, dataset_conf, f"convert {dataset}", module.option_constraints)  # before any output check
    check_output_dir(out_dir, [src])
    return convert(Path(src), Path(out_dir), config, overwrite=overwrite)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataset", choices=list(CONVERTERS), help="which dataset SRC holds")
    parser.add_argument("src", type=Path, help="the dataset's folder, e.g. ../shared/data/shelf")
    parser.add_argument("out", type=Path, help="scene folder to write")
    parser.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    g = parser.add_argument_group("dataset options (unset: the dataset's default_conf)")
    P, Z, S, Q = panoptic.default_conf, pizza.default_conf, shelf.default_conf, pose2sim.default_conf
    opt = dict(default=argparse.SUPPRESS)  # unset options stay out of the config
    g.add_argument("--cameras", type=lambda s: [c for c in s.split(",") if c], **opt,
                   help="[panoptic] comma-separated HD camera names, e.g. 00_00,00_03 "
                        "(default: --num-cameras spread around the dome)")
    g.add_argument("--num-cameras", type=int, **opt,
                   help=f"[panoptic] HD cameras spread evenly in azimuth (default {P['num_cameras']})")
    g.add_argument("--noise-px", type=float, **opt,
                   help=f"[panoptic] std of Gaussian noise on the projected joints, px "
                        f"(default {P['noise_px']})")
    g.add_argument("--seed", type=int, **opt,
                   help=f"[panoptic] seed of the noise and of the entry order (default {P['seed']})")
    g.add_argument("--min-confidence", type=float, **opt,
                   help=f"[panoptic] GT joints below this confidence are missing "
                        f"(default {P['min_confidence']})")
    g.add_argument("--min-visible-joints", type=int, **opt,
                   help=f"[panoptic] joints a person needs in a view to be observed "
                        f"(default {P['min_visible_joints']})")
    g.add_argument("--camera-model", choices=["OPENCV", "FULL_OPENCV"], **opt,
                   help=f"[panoptic, pizza] FULL_OPENCV keeps the k3 distortion term, OPENCV drops it "
                        f"(default panoptic {P['camera_model']}, pizza {Z['camera_model']})")
    g.add_argument("--media", choices=["copy", "symlink"], **opt,
                   help=f"[pose2sim] copy the videos or symlink them (default {Q['media']})")
    g.add_argument("--binning-factor", type=int, **opt,
                   help=f"[pose2sim] Qualisys binning factor (default {Q['binning_factor']})")
    g.add_argument("--max-median-error-frac", type=float, **opt,
                   help=f"[shelf] identity gate: median joint distance / projected person height "
                        f"(default {S['max_median_error_frac']})")
    g.add_argument("--min-common-joints", type=int, **opt,
                   help=f"[shelf] identity gate: joints shared by detection and GT person "
                        f"(default {S['min_common_joints']})")


def config_from_args(args: argparse.Namespace) -> dict:
    """The options the user actually gave (the rest come from the dataset's default_conf)."""
    return {key: getattr(args, key) for key in _OPTIONS if getattr(args, key, None) is not None}


def cli(args: argparse.Namespace) -> int:
    from pme_sfm.options import command_line_options

    config = command_line_options(args, config_from_args)
    _, default_conf = CONVERTERS[args.dataset]
    wrong = sorted(set(config) - set(default_conf))
    if wrong:
        flags = ", ".join("--" + k.replace("_", "-") for k in wrong)
        raise InputError(f"convert {args.dataset}: {flags} do(es) not apply to {args.dataset} "
                         f"(only to {', '.join(sorted({_OPTIONS[k] for k in wrong}))})")
    out = main(args.dataset, args.src, args.out, config, overwrite=args.overwrite)
    logger.info("scene written to %s", out)
    return 0
