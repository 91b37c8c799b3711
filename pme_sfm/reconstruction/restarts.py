"""Step 4 of ``reconstruct``: the cameras' poses by COLMAP's mapper, restarted with further seeds
until two runs agree, or once when one run is complete and large (or from fixed poses, without a mapper).

The mapper runs in a child process (``pme_sfm.child_process``) that Ctrl-C and ``mapper_timeout_s``
end; its models come back through ``work_dir/run<i>/models``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pme_sfm.atomic import disk_full_hint
from pme_sfm.errors import ReconstructionError, StageError
from pme_sfm.reconstruction import mapping
from pme_sfm.reconstruction.database import ColmapDatabase
from pme_sfm.reconstruction.pairs import Correspondences, VerifiedPairs, failure_reason
from pme_sfm.scene import Scene

logger = logging.getLogger(__name__)


@dataclass
class MapperRuns:
    """The model kept and how it was chosen."""

    model: object                                    # pycolmap.Reconstruction, model units
    fixed: bool                                      # poses fixed by fixed_cam_from_world (no mapper)
    runs: list[dict] = field(default_factory=list)   # per run: seed, registered, observations, ...
    kept: dict | None = None                         # the kept run's record (mapper runs only)
    other_models: dict[str, list[str]] = field(default_factory=dict)  # {camera: cameras of its separate model}


def map_cameras(scene: Scene, corr: Correspondences, pairs: VerifiedPairs, db: ColmapDatabase, work_dir: Path,
                conf: dict) -> MapperRuns:
    """The model of the mapper run that agrees with the two-view geometries and explains the most
    (``mapper_restarts`` runs at most), or the model of the fixed poses. ``work_dir``: scratch."""
    noise = float(conf["joint_noise_px"])
    fixed = conf["fixed_cam_from_world"]
    if fixed:
        fixed_poses = {c: (np.asarray(R, float).reshape(3, 3), np.asarray(t, float).reshape(3))
                       for c, (R, t) in fixed.items()}
        model = mapping.model_from_fixed_cameras(scene.cameras, corr.observations, db.image_ids, fixed_poses,
                                               conf["triangulation_max_error"] * noise, conf["min_tri_angle_deg"],
                                               conf["min_track_length"])
        return MapperRuns(model=model, fixed=True)
    models, runs, best = _restarts(db, work_dir, conf)
    if not models or models[0].num_reg_images() < 2:
        reasons = {c: failure_reason(c, pairs.diagnostics[c], corr.shared, conf, {}) for c in scene.camera_names}
        raise ReconstructionError("no camera pair could be reconstructed: " +
                                  "; ".join(f"{c}: {r}" for c, r in reasons.items()))
    other_models: dict[str, list[str]] = {}
    for other in models[1:]:
        names = sorted(other.image(i).name for i in other.reg_image_ids())
        for n in names:
            other_models.setdefault(n, [m for m in names if m != n])
    return MapperRuns(model=models[0], fixed=False, runs=runs, kept=best, other_models=other_models)


def _restarts(db: ColmapDatabase, work_dir: Path, conf: dict) -> tuple[list, list[dict], dict | None]:
    """Mapper runs with seeds seed, seed + 1, ... until two agree or one is complete and large:
    (models of the best run, largest first; a record per run; the best run's record)."""
    noise = float(conf["joint_noise_px"])
    paired_cameras = {c for pair in db.geometries for c in pair}
    models, restarts, best = [], [], None
    for run in range(max(int(conf["mapper_restarts"]), 1) if db.geometries else 0):
        seed = int(conf["seed"]) + run
        run_models, usage = _map(db.path, work_dir / f"run{run}", conf, noise, seed)
        restarts.append({"seed": seed, **_model_size(run_models[0] if run_models else None, db.image_ids,
                                                     db.geometries, conf["max_two_view_disagreement_deg"]),
                         **usage})
        if run_models and (best is None or _size_key(restarts[-1]) > _size_key(best)):
            models, best = run_models, restarts[-1]
        if len(restarts) == 1 and _complete_and_large(best, len(paired_cameras),
                                                      conf["single_run_min_observations"]):
            break  # further seeds change such a model by a fraction of a percent (docs/scale.md)
        if len(restarts) >= 2 and _runs_agree(restarts):
            break  # two runs found the same model: a third would not change the choice
    if restarts:
        logger.info("mapper runs (seed: registered cameras, observations, median deg from the two-view "
                    "rotations): %s", ", ".join(f"{r['seed']}: {r['registered']}, {r['observations']}, "
                                                f"{r['two_view_rotation_deg']}" for r in restarts))
    if best is not None and not best["agrees_with_pairs"]:
        logger.warning("no mapper run agrees with the camera pairs' two-view geometries (best: %s deg from "
                       "them, median over pairs); the cameras may be depth-reversed (180 deg off). Try more "
                       "mapper_restarts or another seed", best["two_view_rotation_deg"])
    return models, restarts, best


def _map(db_path: Path, work_dir: Path, conf: dict, noise: float, seed: int) -> tuple[list, dict]:
    """One mapper run with ``seed``: its models, largest first, and the child's CPU seconds and peak
    memory. The mapper runs in a child process that Ctrl-C and ``mapper_timeout_s`` end (COLMAP's
    C++ loop does not return to Python)."""
    import pycolmap

    from pme_sfm import child_process

    overrides = conf["incremental_options"] if conf["mapper"] == "incremental" else conf["global_options"]
    args = (db_path, work_dir, conf["mapper"], noise, conf["min_num_inliers"], seed, overrides,
            int(pycolmap.logging.minloglevel))
    try:
        folders, usage = child_process.call(mapping.map_to_disk_with_usage, args, timeout_s=conf["mapper_timeout_s"],
                                            what=f"COLMAP's {conf['mapper']} mapper (seed {seed})")
    except child_process.ChildTimeout as e:
        raise ReconstructionError(f"{e}; raise mapper_timeout_s, or check the joints for degenerate input "
                                  "(e.g. every joint at one pixel)") from None
    except StageError as e:
        raise StageError(f"{e}{disk_full_hint(work_dir.parent)}") from None
    return [pycolmap.Reconstruction(folder) for folder in folders], usage


def _model_size(model, image_ids: dict[str, int], geometries: dict, max_disagreement_deg: float) -> dict:
    """What a mapper run explains, for choosing between runs: whether it agrees with the two-view
    geometries, registered cameras, observations (None: the run made no model)."""
    if model is None:
        return {"registered": 0, "observations": 0, "two_view_rotation_deg": None, "agrees_with_pairs": False}
    disagreement = mapping.two_view_disagreement_deg(mapping.registered_cam_from_world(model, image_ids), geometries)
    return {"registered": int(model.num_reg_images()),
            "observations": int(sum(p.track.length() for p in model.points3D.values())),
            "two_view_rotation_deg": None if disagreement is None else round(disagreement, 2),
            "agrees_with_pairs": disagreement is None or disagreement <= max_disagreement_deg}


def _size_key(size: dict) -> tuple[bool, int, int]:
    # A depth-reversed model is wrong everywhere; one registering fewer cameras is right where it is.
    return size["agrees_with_pairs"], size["registered"], size["observations"]


def _complete_and_large(run: dict | None, num_paired_cameras: int, min_observations: int | None) -> bool:
    """The run registers every camera of a verified pair, agrees with their two-view geometries and
    explains at least ``min_observations`` joints (None: never enough). On recordings two seeds then
    differ by < 0.1% in observations (Shelf 33911 / 33892); a single instant's few joints (pizza: 124)
    still need two runs that agree."""
    return (run is not None and min_observations is not None and run["agrees_with_pairs"]
            and run["registered"] == num_paired_cameras and run["observations"] >= min_observations)


def _runs_agree(runs: list[dict], rel: float = 0.01) -> bool:
    """The two largest runs agree with the two-view geometries, register the same number of cameras
    and explain observations within ``rel``: a further run would not change the choice."""
    a, b = sorted(runs, key=_size_key, reverse=True)[:2]
    return (a["agrees_with_pairs"] and b["agrees_with_pairs"] and a["registered"] == b["registered"]
            and a["observations"] - b["observations"] <= rel * a["observations"])
