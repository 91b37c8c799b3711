"""The whole pipeline: `pme-sfm run SCENE -o OUT` and `pme-sfm demo`.

``run`` chains every stage that applies, each a ``main(...)`` of its own module:
detection (only when the scene has media but no poses/), cross-view matching, COLMAP
reconstruction and exports. A stage whose output exists is skipped unless ``overwrite``.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import time
from pathlib import Path

from pme_sfm.errors import InputError
from pme_sfm.options import BOOL, OBJECT, merge_options

logger = logging.getLogger(__name__)

default_conf = {
    "overwrite": False,      # re-run stages whose outputs exist
    "detect": {},            # options of pme_sfm.detect.detect_people (used only when poses/ is missing)
    "sync": {"sync": "none"},  # options of pme_sfm.sync.synchronize; "sync": auto|none|FILE (time offsets)
    "intrinsics": {"mode": "known"},  # options of pme_sfm.reconstruction.intrinsics; "mode": known|refine|unknown
    "match": {},             # options of pme_sfm.matching.match_people
    "reconstruct": {},       # options of pme_sfm.reconstruction.reconstruct
    "overlays": True,        # draw matched people on the first frame of each view (blank canvas without media)
    "view": False,           # write the Rerun recording OUT/recording.rrd at the end (pme_sfm.viewer, rerun-sdk)
}


def _needs_detection(scene_dir: Path) -> bool:
    from pme_sfm.scene import find_media, read_cameras

    if (scene_dir / "poses").is_dir():
        return False
    cameras = read_cameras(scene_dir / "cameras.json")
    if not any(find_media(scene_dir, cam) for cam in cameras):
        raise InputError(f"{scene_dir}: no poses/ and no videos/ or images/ to detect people in")
    return True


option_constraints = {"overwrite": BOOL, "detect": OBJECT, "sync": OBJECT, "intrinsics": OBJECT, "match": OBJECT,
                      "reconstruct": OBJECT, "overlays": BOOL, "view": BOOL}


def merge_conf(config: dict | None) -> dict:
    """``default_conf`` updated by ``config``, with every stage's options checked (InputError)."""
    from pme_sfm.reconstruction import intrinsics
    from pme_sfm.sync import synchronize
    from pme_sfm.detect import detect_people
    from pme_sfm.matching import match_people
    from pme_sfm.reconstruction import reconstruct

    conf = merge_options(config, default_conf, "run", option_constraints)
    detect_people.merge_conf(conf["detect"])
    synchronize.run_conf(conf["sync"])
    intrinsics.check_conf(conf["intrinsics"])
    match_people.merge_conf({**conf["match"], "overwrite": True})
    reconstruct.merge_conf({**conf["reconstruct"], "overwrite": True})
    return conf


def main(scene_dir: str | Path, out_dir: str | Path, config: dict | None = None) -> Path:
    """Run every applicable stage on ``scene_dir``; outputs go to ``out_dir``. Returns ``out_dir``."""
    from pme_sfm.reconstruction import intrinsics
    from pme_sfm.sync import synchronize
    from pme_sfm.atomic import check_output_dir
    from pme_sfm.detect import detect_people
    from pme_sfm.scene import load_scene
    from pme_sfm import child_process
    from pme_sfm.matching import match_people
    from pme_sfm.processes import num_processes

    conf = merge_conf(config)  # every stage's options and the output folder before the long stages
    scene_dir, out_dir = Path(scene_dir), Path(out_dir)
    if not (scene_dir / "cameras.json").is_file():
        raise InputError(f"{scene_dir / 'cameras.json'}: missing; a scene needs cameras.json")
    check_output_dir(out_dir, [scene_dir], replace=False)
    child_process.prestart()  # the mapper's child process server loads while the first stages run
    if conf["view"]:
        from pme_sfm.viewer import require_rerun

        require_rerun()  # --view without rerun-sdk: say so now, not after the reconstruction
    timings: dict[str, float] = {}
    intrinsics_conf = intrinsics.check_conf(conf["intrinsics"])
    scene_dir, initial_cameras = _initial_intrinsics(scene_dir, out_dir, intrinsics_conf)
    if _needs_detection(scene_dir):
        with _timed(timings, "detect_s"):
            detect_people.main(scene_dir, conf["detect"])
    scene_dir, sync_s = synchronize.run_step(scene_dir, out_dir, conf["sync"], conf["overwrite"])
    if sync_s is not None:
        timings["sync_s"] = sync_s
    # once: reading thousands of pose files costs seconds per stage (in matching's processes)
    scene = load_scene(scene_dir, processes=num_processes(match_people.merge_conf(conf["match"])["processes"]))
    identities = _match(scene_dir, out_dir, conf, timings, scene)
    scene = scene.without_features()  # the re-ID features are matching's; the rest need not hold them
    _reconstruct(scene_dir, identities, out_dir, conf, intrinsics_conf, initial_cameras, sync_s is not None,
                 timings, scene)
    if conf["overlays"] and (conf["overwrite"] or not (out_dir / "overlays").is_dir()):
        _draw_overlays(scene_dir, identities, out_dir / "overlays")
    if conf["view"]:
        from pme_sfm import viewer

        with _timed(timings, "view_s"):
            viewer.main(out_dir, scene_dir)
    logger.info("pipeline timings: %s", {k: round(v, 2) for k, v in timings.items()})
    return out_dir


@contextlib.contextmanager
def _timed(timings: dict[str, float], key: str):
    t0 = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - t0


def _initial_intrinsics(scene_dir: Path, out_dir: Path, intrinsics_conf: dict):
    """With --intrinsics refine|unknown: the scene seen with the starting intrinsics (OUT/intrinsics/initial)."""
    from pme_sfm.reconstruction import intrinsics
    from pme_sfm.atomic import claim_output_dir

    if intrinsics_conf["mode"] == "known":
        return scene_dir, None
    claim_output_dir(out_dir, [scene_dir])
    initial_cameras = intrinsics.initial_cameras(scene_dir / "cameras.json", intrinsics_conf)
    return intrinsics.write_view(scene_dir, initial_cameras, out_dir / "intrinsics" / "initial"), initial_cameras


def _match(scene_dir: Path, out_dir: Path, conf: dict, timings: dict, scene) -> Path:
    from pme_sfm.matching import match_people

    identities = out_dir / "identities.jsonl"
    if not conf["overwrite"] and identities.is_file():
        logger.info("matching: %s exists, skipped (use --overwrite to redo)", identities)
        return identities
    with _timed(timings, "match_s"):
        # the re-ID features are matching's alone: dropped once pooled (the scene goes on without them)
        return match_people.main(scene_dir, out_dir, {**conf["match"], "overwrite": True}, scene=scene,
                                 release_features=True)


def _reconstruct(scene_dir: Path, identities: Path, out_dir: Path, conf: dict, intrinsics_conf: dict,
                 initial_cameras, synced: bool, timings: dict, scene) -> None:
    from pme_sfm.reconstruction import intrinsics
    from pme_sfm.sync import synchronize
    from pme_sfm.reconstruction import reconstruct

    if not conf["overwrite"] and (out_dir / "report.json").is_file():
        logger.info("reconstruction: %s exists, skipped (use --overwrite to redo)", out_dir / "report.json")
        return
    recon_scene, intrinsics_report = scene_dir, None
    if initial_cameras is not None:
        with _timed(timings, "intrinsics_s"):
            recon_scene, intrinsics_report = intrinsics.estimate(scene_dir, identities, out_dir, conf["reconstruct"],
                                                                 intrinsics_conf, initial_cameras)
    with _timed(timings, "reconstruct_s"):
        reconstruct.main(recon_scene, identities, out_dir, {**conf["reconstruct"], "overwrite": True},
                         scene=scene if recon_scene == scene_dir else None)  # else other intrinsics
    if intrinsics_report is not None:
        intrinsics.add_to_report(out_dir, intrinsics_report)
    if synced:
        synchronize.add_to_report(out_dir)


def _draw_overlays(scene_dir: Path, identities_path: Path, overlays_dir: Path) -> None:
    from pme_sfm.export import overlays
    from pme_sfm.scene import read_identities

    overlays.draw_overlays(scene_dir, read_identities(identities_path), overlays_dir, overwrite=True)
    logger.info("overlays of the matched people: %s (all views: all_views.jpg)", overlays_dir)


def summarize(out_dir: Path) -> str:
    """A few lines for the terminal from OUT/report.json and OUT/matching.json."""
    report_path = out_dir / "report.json"
    if not report_path.is_file():
        return f"no report in {out_dir}"
    report = json.loads(report_path.read_text())
    registered = report.get("cameras_registered", [])
    failed = report.get("cameras_not_registered", {})
    lines = [f"  cameras registered: {len(registered)}/{len(registered) + len(failed)} "
             f"({', '.join(registered)})"]
    lines += [f"  not registered: {cam}: {why}" for cam, why in failed.items()]
    lines.append(f"  3D points: {report.get('num_points3D')}, mean reprojection error "
                 f"{report.get('mean_reprojection_error_px', float('nan')):.2f} px, "
                 f"metric scale factor {report.get('scale_factor', float('nan')):.4g}")
    matching_path = out_dir / "matching.json"
    if matching_path.is_file():
        matching = json.loads(matching_path.read_text())
        counts = matching.get("counts", {})
        lines.append(f"  matching ({'+'.join(matching.get('cues', []))}): {counts.get('identities')} people, "
                     f"{counts.get('matched')} of {counts.get('detections')} detections matched")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- CLI

def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", type=Path, help="scene folder (cameras.json + poses/ or media)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    parser.add_argument("--num-people", type=int, default=None,
                        help="number of people (default: estimated from the data)")
    parser.add_argument("--models-dir", type=Path, default=None,
                        help="folder with the ONNX models for detection (or $PME_SFM_MODELS)")
    parser.add_argument("--engine", choices=("local", "ray"), default=None,
                        help="detection engine (default local); ray: chunks of frames on Ray workers, "
                             'with `"detect": {"ray_address": ..., "ray_workers": ...}` in --config '
                             '(pip install -e ".[ray]")')
    parser.add_argument("--mapper", choices=("incremental", "global"), default=None,
                        help="COLMAP mapper (default: the reconstruction stage's default)")
    parser.add_argument("--scene-features", action=argparse.BooleanOptionalAction, default=None,
                        help="background SIFT in the same images as the joints "
                             "(default: on when the scene has videos/ or images/)")
    parser.add_argument("--stature-m", type=float, default=None,
                        help="metric scale: the people's median height in metres (default: the reconstruction's, 1.75)")
    parser.add_argument("--camera-distance", nargs=3, metavar=("CAM_A", "CAM_B", "METRES"), default=None,
                        help="metric scale from a known distance between two cameras instead")
    parser.add_argument("--world-frame", choices=("camera", "floor"), default=None,
                        help="camera: the first camera's frame (default); floor: z up, floor at z = 0")
    parser.add_argument("--sync", default=None,
                        help="time offsets between the cameras: none (default: frames aligned by index), "
                             "auto (from the people's motion) or FILE.json {camera: offset_frames}")
    parser.add_argument("--intrinsics", choices=("known", "refine", "unknown"), default=None,
                        help="known (default): cameras.json's, fixed; refine: start from them, bundle adjustment "
                             "refines the focal length; unknown: cameras.json has model + size only")
    parser.add_argument("--fps", type=float, default=None,
                        help="frame rate of the TRC marker files (default: the videos' rate, else 30)")
    parser.add_argument("--config", type=Path, default=None,
                        help='JSON file with stage options, e.g. {"match": {"track_length": 5}, '
                             '"reconstruct": {"joint_noise_px": 4}} (keys: each stage\'s default_conf); '
                             "the flags above win")
    parser.add_argument("--overwrite", action="store_true", help="re-run stages whose outputs exist")
    parser.add_argument("--view", action="store_true",
                        help="also write the Rerun recording OUT/recording.rrd (as `pme-sfm view OUT --scene "
                             "SCENE`; needs rerun-sdk: pip install -e \".[viewer]\")")


def read_run_config(path: Path) -> dict:
    """A --config file: {"detect": {...}, "match": {...}, "reconstruct": {...}, "overlays": bool}."""
    from pme_sfm.scene import load_json

    data = load_json(Path(path), "a JSON object of stage options")
    try:
        _check_run_keys(data, "expected")
        merge_conf(data)  # every option checked now, and the error names the file
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    return data


RUN_STAGES = ("detect", "sync", "intrinsics", "match", "reconstruct")


def _check_run_keys(data, what: str) -> None:
    allowed = set(RUN_STAGES) | {"overlays", "overwrite", "view"}
    if not isinstance(data, dict) or set(data) - allowed:
        raise InputError(f"{what} an object with keys among {list(RUN_STAGES) + ['overlays']}, "
                         f"got {sorted(data) if isinstance(data, dict) else type(data).__name__}")
    for stage in RUN_STAGES:
        if not isinstance(data.get(stage, {}), dict):
            raise InputError(f"{stage!r} must be an object of {stage} options")


def run_options_from_flags(args: argparse.Namespace) -> dict:
    """The flags of `run` as its options: {"overwrite", "view", "detect": {...}, ..., "reconstruct": {...}}."""
    conf: dict = {"overwrite": args.overwrite}
    if args.view:
        conf["view"] = True
    for stage in RUN_STAGES:
        conf[stage] = {}
    if args.intrinsics is not None:
        conf["intrinsics"]["mode"] = args.intrinsics
    if args.sync is not None:
        conf["sync"]["sync"] = args.sync
    if args.num_people is not None:
        conf["match"]["num_people"] = args.num_people
    if args.models_dir is not None:
        conf["detect"]["models_dir"] = str(args.models_dir)
    if args.engine is not None:
        conf["detect"]["engine"] = args.engine
    if args.mapper is not None:
        conf["reconstruct"]["mapper"] = args.mapper
    if args.scene_features is not None:
        conf["reconstruct"]["scene_features"] = args.scene_features
    if args.stature_m is not None:
        conf["reconstruct"]["stature_m"] = args.stature_m
    if args.world_frame is not None:
        conf["reconstruct"]["world_frame"] = args.world_frame
    if args.fps is not None:
        conf["reconstruct"]["fps"] = args.fps
    if args.camera_distance is not None:
        from pme_sfm.reconstruction.reconstruct import parse_camera_distance

        conf["reconstruct"]["camera_distance"] = parse_camera_distance(args.camera_distance)
    return conf


def _run_config(args: argparse.Namespace) -> dict:
    """Defaults < --config FILE < --set STAGE.KEY=VALUE < the flags typed; every option checked now."""
    from pme_sfm.options import command_line_options

    conf = command_line_options(args, run_options_from_flags, read_file=read_run_config)
    if getattr(args, "set", None):
        try:
            _check_run_keys(conf, "--set")
            merge_conf(conf)
        except InputError as e:
            raise InputError(f"--set: {e}") from None
    return conf


def run_cli(args: argparse.Namespace) -> int:
    out = main(args.scene, args.output, _run_config(args))
    print(f"outputs in {out}\n{summarize(out)}")
    return 0 if _num_registered(out) > 0 else 1


def _num_registered(out_dir: Path) -> int:
    report_path = out_dir / "report.json"
    if not report_path.is_file():
        return 0
    return len(json.loads(report_path.read_text()).get("cameras_registered", []))


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-o", "--output", type=Path, default=Path("outputs/demo"),
                        help="folder for the synthetic scene (OUT/scene) and the results (OUT/result)")
    parser.add_argument("--preset", default="default", help="synthetic scene preset (scenes/*.json)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the synthetic scene")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames of the synthetic scene (default: the preset's)")


def demo(out_dir: Path, preset: str = "default", seed: int = 0, frames: int | None = None) -> dict:
    """Synthesise a scene, run the pipeline on it, evaluate against its ground truth."""
    from pme_sfm.evaluation.ground_truth import evaluate
    from pme_sfm.synth.synthesize import main as synthesize

    overrides = {"seed": seed} if frames is None else {"seed": seed, "num_frames": frames}
    scene_dir = synthesize(out_dir / "scene", preset=preset, overrides=overrides)
    result_dir = main(scene_dir, out_dir / "result", {"overwrite": True})
    return evaluate(scene_dir, result_dir)


def demo_cli(args: argparse.Namespace) -> int:
    from pme_sfm.evaluation.ground_truth import format_table

    figures = demo(args.output, args.preset, args.seed, args.frames)
    print(f"synthetic scene: {args.output / 'scene'}\nresults: {args.output / 'result'}")
    print(summarize(args.output / "result"))
    print(format_table({"demo": figures}))
    return 0


# cli.py looks for add_arguments/cli when a module serves one command; this one serves two.
add_arguments = add_run_arguments
cli = run_cli
