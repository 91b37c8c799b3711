#!/usr/bin/env python
"""Background SIFT only, as plain COLMAP would do it: the baseline what the people add is measured against.

    python tools/sift_baseline.py SCENE OUT

SIFT on each camera's background image (people masked when poses exist, ``pme_sfm.reconstruction.scene_features``),
all pairs matched, two-view geometry by ``pycolmap.geometric_verification``, incremental mapping with the intrinsics
of cameras.json held fixed. Writes ``OUT/database.db`` and the largest model to ``OUT/sparse/0`` (images named after
the cameras, point colours from the images). Used by tools/eval_scene_features.py (mode ``sift``).
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

import pme_sfm  # noqa: F401  (before pycolmap: see README)
from pme_sfm.errors import InputError

logger = logging.getLogger("sift_baseline")


def point_colors(rec, images: dict[str, np.ndarray]) -> None:
    """Colour every 3D point of a pycolmap Reconstruction from the first track element's image (RGB)."""
    by_id = {img_id: images.get(img.name) for img_id, img in rec.images.items()}
    for pt in rec.points3D.values():
        for el in pt.track.elements:
            img = by_id.get(el.image_id)
            if img is None:
                continue
            x, y = rec.images[el.image_id].points2D[el.point2D_idx].xy - 0.5
            xi = int(np.clip(round(x), 0, img.shape[1] - 1))
            yi = int(np.clip(round(y), 0, img.shape[0] - 1))
            pt.color = img[yi, xi, ::-1].astype(np.uint8)
            break


def mapper_options(conf: dict, overrides: dict):
    """COLMAP's incremental mapper with fixed intrinsics; ``overrides`` set dotted option paths."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.extract_colors = False  # no image files named like the images; coloured from the images instead
    opts.ba_refine_focal_length = opts.ba_refine_principal_point = opts.ba_refine_extra_params = False
    opts.mapper.abs_pose_refine_focal_length = opts.mapper.abs_pose_refine_extra_params = False
    opts.random_seed = int(conf["seed"])
    opts.min_model_size = 2
    # with few, widely spaced cameras most background features are seen by two cameras only;
    # COLMAP's default ignores such tracks and then no initial pair triangulates anything
    opts.triangulation.ignore_two_view_tracks = False
    for key, value in overrides.items():
        target = opts
        *path, last = key.split(".")
        for part in path:
            target = getattr(target, part)
        if not hasattr(target, last):
            raise InputError(f"unknown mapper option {key!r}")
        setattr(target, last, value)
    return opts


def write_database(db_path: Path, cameras: dict, features: dict, matches: dict, conf: dict) -> None:
    import pycolmap

    from pme_sfm.reconstruction.scene_features import write_scene_features

    image_ids = {name: i + 1 for i, name in enumerate(features)}
    with pycolmap.Database.open(str(db_path)) as db:
        for name, image_id in image_ids.items():
            db.write_camera(cameras[name].to_pycolmap(camera_id=image_id), use_camera_id=True)
            db.write_image(pycolmap.Image(name=name, camera_id=image_id, image_id=image_id), use_image_id=True)
    write_scene_features(db_path, image_ids, features, matches)
    tvg_opts = pycolmap.TwoViewGeometryOptions()
    tvg_opts.ransac.max_error = float(conf["max_error_px"])
    tvg_opts.min_num_inliers = int(conf["min_num_matches"])
    tvg_opts.compute_relative_pose = True  # the mapper initialises from the stored pose; without it: "bad initial pair"
    pycolmap.set_random_seed(int(conf["seed"]))
    pycolmap.geometric_verification(str(db_path), two_view_geometry_options=tvg_opts)


def sift_only_reconstruction(scene_dir: str | Path, out_dir: str | Path, config: dict | None = None) -> Path:
    """The SIFT-only model of a scene (see the module's docstring); returns ``out_dir/sparse/0``.

    ``config``: options of ``pme_sfm.reconstruction.scene_features`` plus ``"mapper"`` (dotted
    ``pycolmap.IncrementalPipelineOptions`` fields). Raises InputError when nothing can be reconstructed.
    """
    import pycolmap

    from pme_sfm.atomic import atomic_dir, write_colmap_model
    from pme_sfm.reconstruction.scene_features import extract_scene_features, merge_conf
    from pme_sfm.scene import read_cameras

    config = dict(config or {})
    mapper_overrides = config.pop("mapper", {}) or {}
    conf = merge_conf(config)
    scene_dir, out_dir = Path(scene_dir), Path(out_dir)
    cameras = read_cameras(scene_dir / "cameras.json")
    features, matches, images = extract_scene_features(scene_dir, conf)
    opts = mapper_options(conf, mapper_overrides)
    with atomic_dir(out_dir, inputs=[scene_dir]) as tmp:
        write_database(tmp / "database.db", cameras, features, matches, conf)
        with tempfile.TemporaryDirectory() as empty, tempfile.TemporaryDirectory() as work:
            recs = pycolmap.incremental_mapping(str(tmp / "database.db"), empty, work, opts)
        if not recs:
            raise InputError(f"{scene_dir}: SIFT-only reconstruction failed: no initial pair among "
                             f"{len(matches)} matched camera pair(s) "
                             f"({ {f'{a}-{b}': len(m) for (a, b), m in matches.items()} })")
        rec = max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        point_colors(rec, images)
        write_colmap_model(rec, tmp / "sparse" / "0")
        logger.info("SIFT only: %d of %d cameras registered, %d points", rec.num_reg_images(),
                    len(cameras), rec.num_points3D())
    return out_dir / "sparse" / "0"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", type=Path, help="scene folder with cameras.json and videos/ or images/")
    parser.add_argument("out", type=Path, help="output folder (database.db, sparse/0)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        print(sift_only_reconstruction(args.scene, args.out))
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
