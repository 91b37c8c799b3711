"""Stage `pme-sfm sync`: time offsets between unsynchronised cameras, and the scene resampled onto
the reference camera's timeline.

```
pme-sfm sync SCENE -o OUT [--sync auto|none|FILE] [--reference-camera CAM] [--max-offset-s 4]
```
- ``auto``: offsets estimated from the people's motion (``pme_sfm.sync.timesync``); ``none``: all 0
  (today's behaviour, frames aligned by index); ``FILE``: a JSON object {camera: offset_frames}
  (or a sync.json written by this stage). Offsets are in each camera's own frames: camera c's frame
  f shows reference time (f + offset_frames[c]) / fps_c.
- Frame rates: cameras.json ``fps`` per camera, else the video's rate, else 30.

Outputs (OUT/), SCENE is never modified:
- sync.json: {"reference_camera", "method", "cameras": {cam: {"offset_frames", "offset_frames_integer",
  "offset_s", "fps", "confidence", "evidence": {"offsets_frames": [...], "score": [...]}}}, "pairs",
  "warnings", "timing_s"}
- sync.png: the score against offset of every camera (OpenCV drawing).
- synced/: the scene on the reference timeline (cameras.json, poses/ resampled; videos/, images/ and gt/
  are symbolic links to SCENE's). Later stages read it as their scene.
"""
from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path

import numpy as np

from pme_sfm.sync import timesync
from pme_sfm.atomic import atomic_dir, staged_outputs, write_json
from pme_sfm.errors import InputError
from pme_sfm.options import BOOL, OBJECT, TEXT, Number, command_line_options, is_number, merge_options
from pme_sfm.scene import load_json, load_scene, write_cameras, write_pose_frames

logger = logging.getLogger(__name__)

default_conf = {
    "sync": "auto",              # auto | none | path of a JSON file {camera: offset_frames}
    "estimate": {},              # options of pme_sfm.sync.timesync (reference_camera, max_offset_s, ...)
    "default_fps": 30.0,         # frame rate of cameras with no fps in cameras.json and no video
    "overwrite": False,          # replace existing outputs
}
option_constraints = {"sync": TEXT, "estimate": OBJECT, "default_fps": Number(0, 10**4, low_open=True),
                      "overwrite": BOOL}


# ----------------------------------------------------------------------------- inputs

def camera_fps(scene_dir: Path, cameras, default_fps: float) -> dict[str, float]:
    """Each camera's frame rate: cameras.json ``fps``, else its video's, else ``default_fps``."""
    raw = load_json(scene_dir / "cameras.json").get("cameras", {})
    out = {}
    for name in cameras:
        fps = raw.get(name, {}).get("fps") if isinstance(raw.get(name), dict) else None
        if fps is not None:
            if not is_number(fps) or not fps > 0:
                raise InputError(f"{scene_dir / 'cameras.json'}: camera {name!r}: fps must be a positive "
                                 f"number, got {fps!r}")
            out[name] = float(fps)
            continue
        from pme_sfm.scene import find_media

        media = find_media(scene_dir, name)
        if media is not None and media.is_file():
            from pme_sfm.detect.media import open_media

            rate = open_media(media).info().fps
            if rate and rate > 0:
                out[name] = float(rate)
                continue
        out[name] = float(default_fps)
    return out


def read_offsets_file(path: str | Path, cameras) -> dict[str, float]:
    """{camera: offset_frames} from a JSON file: a flat object, or a sync.json of this stage."""
    path = Path(path)
    data = load_json(path, "an object {camera: offset in frames}")
    if isinstance(data, dict) and isinstance(data.get("cameras"), dict) and "reference_camera" in data:
        data = {c: v.get("offset_frames") if isinstance(v, dict) else v for c, v in data["cameras"].items()}
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected an object {{camera: offset in frames}}, got {type(data).__name__}")
    unknown = sorted(set(data) - set(cameras))
    if unknown:
        raise InputError(f"{path}: unknown camera(s) {unknown}; cameras of the scene: {sorted(cameras)}")
    bad = {c: v for c, v in data.items() if not is_number(v) or not math.isfinite(v)}
    if bad:
        raise InputError(f"{path}: offsets must be numbers of frames, got {bad}")
    return {c: float(data.get(c, 0.0)) for c in cameras}


# ----------------------------------------------------------------------------- outputs

def draw_evidence(result: timesync.SyncResult, path: Path, width: int = 900, row_h: int = 160) -> Path:
    """sync.png: per camera, score against offset (its own frames) with the chosen offset marked."""
    import cv2

    cams = [c for c in result.fps if c != result.reference]
    img = np.full((max(1, len(cams)) * row_h + 30, width, 3), 255, np.uint8)
    cv2.putText(img, f"time offset evidence (reference {result.reference})", (10, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    for r, cam in enumerate(cams):
        y0, x0, x1 = 30 + r * row_h, 70, width - 20
        y1 = y0 + row_h - 40
        cv2.rectangle(img, (x0, y0), (x1, y1), (180, 180, 180), 1)
        label = (f"{cam}: {result.offset_frames[cam]:+.2f} frames ({result.offset_s(cam):+.3f} s), "
                 f"confidence {result.confidence[cam]:.2f}")
        cv2.putText(img, label, (x0, y1 + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        if cam not in result.evidence:
            cv2.putText(img, "no evidence", (x0 + 10, y0 + 30), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 200), 1)
            continue
        grid, score = result.evidence[cam]
        lo, hi = float(grid.min()), float(grid.max())
        smax = float(score.max()) or 1.0
        xs = x0 + (grid - lo) / max(hi - lo, 1e-9) * (x1 - x0)
        ys = y1 - score / smax * (y1 - y0 - 5)
        pts = np.stack([xs, ys], 1).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [pts], False, (160, 60, 0), 1, cv2.LINE_AA)
        xo = int(x0 + (result.offset_frames[cam] - lo) / max(hi - lo, 1e-9) * (x1 - x0))
        cv2.line(img, (xo, y0), (xo, y1), (0, 0, 220), 1)
        for v in (lo, 0.0, hi):
            xv = int(x0 + (v - lo) / max(hi - lo, 1e-9) * (x1 - x0))
            cv2.putText(img, f"{v:+.0f}", (xv - 12, y1 + 32), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: cannot write the image")
    return path


def sync_report(result: timesync.SyncResult, method: str, seconds: float) -> dict:
    cams = {}
    for c in result.fps:
        entry = {"offset_frames": round(float(result.offset_frames[c]), 4),
                 "offset_frames_integer": int(result.offset_frames_integer[c]),
                 "offset_s": round(result.offset_s(c), 6), "fps": result.fps[c],
                 "confidence": round(float(result.confidence[c]), 4)}
        if c in result.evidence:
            grid, score = result.evidence[c]
            entry["evidence"] = {"offsets_frames": [float(g) for g in grid],
                                 "score": [round(float(v), 2) for v in score]}
        cams[c] = entry
    pairs = [{"cameras": [p.camera_a, p.camera_b], "best_offset_frames": p.best,
              "subframe_offset_frames": None if not np.isfinite(p.subframe) else round(p.subframe, 4),
              "confidence": round(p.confidence, 4), "tracklet_pairs": p.tracklet_pairs}
             for p in result.pairs]
    return {"reference_camera": result.reference, "method": method,
            "model": "camera frame f shows reference time (f + offset_frames) / fps",
            "cameras": cams, "pairs": pairs, "warnings": result.warnings, "timing_s": round(seconds, 3)}


# ----------------------------------------------------------------------------- stage

def synchronize(scene, fps: dict[str, float], sync: str, estimate_conf: dict | None = None,
                source: Path | None = None) -> tuple[timesync.SyncResult, str]:
    """Offsets of ``scene``'s cameras by ``sync`` (auto | none | FILE); falls back to none (with a
    warning) when the motion cannot tell. Returns (result, method used)."""
    reference = (estimate_conf or {}).get("reference_camera") or next(iter(scene.cameras))
    zero = {c: 0.0 for c in scene.cameras}

    def fixed(offsets, method):
        return timesync.SyncResult(reference, fps, dict(offsets),
                                   {c: int(round(v)) for c, v in offsets.items()},
                                   {c: 1.0 for c in scene.cameras}, {}), method

    if sync == "none":
        return fixed(zero, "none")
    if sync != "auto":
        offsets = read_offsets_file(sync, scene.cameras)
        if offsets[reference] != 0:
            offsets = {c: v - offsets[reference] * fps[c] / fps[reference] for c, v in offsets.items()}
        return fixed(offsets, f"file: {sync}")
    result = timesync.estimate_offsets(scene.cameras, scene.poses, fps, estimate_conf)
    for w in result.warnings:
        logger.warning("sync: %s", w)
    if not result.usable:
        logger.warning("sync: falling back to --sync none (frames aligned by index)")
        res, _ = fixed(zero, "none")
        res.warnings = result.warnings + ["fell back to none"]
        res.pairs = result.pairs
        return res, "none (auto found no usable motion)"
    return result, "auto"


def write_synced_scene(scene, result: timesync.SyncResult, out: Path) -> Path:
    """OUT/synced: poses resampled onto the reference timeline; media and gt linked, not copied."""
    ref = result.reference
    ref_frames = sorted(scene.poses.get(ref, {})) or scene.frames
    frame_range = range(0, (max(ref_frames) + 1) if ref_frames else 0)
    with atomic_dir(out, overwrite=True) as tmp:
        write_cameras(tmp / "cameras.json", scene.cameras)
        for cam, frames in scene.poses.items():
            resampled = timesync.resample_poses(scene.cameras[cam], frames, result.offset_frames[cam],
                                                result.fps[cam], result.fps[ref], frame_range)
            write_pose_frames(tmp / "poses" / cam, resampled)
        for sub in ("videos", "images", "gt"):
            if (scene.root / sub).exists():
                os.symlink((scene.root / sub).resolve(), tmp / sub)
    # the stage's own record inside the view, so a reader of OUT/synced knows what it is
    return out


def main(scene_dir: str | Path, out_dir: str | Path, config: dict | None = None) -> Path:
    """Estimate (or read) the offsets, write OUT/sync.json, OUT/sync.png and OUT/synced/. Returns the
    synced scene folder (OUT/synced)."""
    conf = merge_options(config, default_conf, "sync", option_constraints)
    timesync.check_conf(conf["estimate"])
    scene_dir, out_dir = Path(scene_dir), Path(out_dir)
    synced = out_dir / "synced"
    if (out_dir / "sync.json").is_file() and synced.is_dir() and not conf["overwrite"]:
        raise FileExistsError(f"{out_dir / 'sync.json'} exists (use --overwrite to replace it)")
    sync = str(conf["sync"])
    if sync not in ("auto", "none") and not Path(sync).is_file():
        raise InputError(f"{sync}: offsets file not found (--sync takes auto, none or a JSON file)")
    scene = load_scene(scene_dir)
    fps = camera_fps(scene_dir, scene.cameras, conf["default_fps"])
    t0 = time.perf_counter()
    result, method = synchronize(scene, fps, sync, conf["estimate"])
    seconds = time.perf_counter() - t0
    report = sync_report(result, method, seconds)
    # like every stage: only into a folder pme_sfm wrote, never over the scene, all entries complete
    with staged_outputs(out_dir, overwrite=True, last=("sync.json",), inputs=[scene_dir]) as tmp:
        write_synced_scene(scene, result, tmp / "synced")
        draw_evidence(result, tmp / "sync.png")
        write_json(tmp / "sync.json", report)
    logger.info("sync (%s, %.1f s): %s", method, seconds,
                ", ".join(f"{c} {result.offset_frames[c]:+.2f} fr" for c in scene.cameras))
    return synced


def read_sync_report(out_dir: Path) -> dict | None:
    path = Path(out_dir) / "sync.json"
    return json.loads(path.read_text()) if path.is_file() else None


# ----------------------------------------------------------------------------- CLI

def add_arguments(parser) -> None:
    parser.add_argument("scene", type=Path, help="scene folder")
    parser.add_argument("-o", "--output", type=Path, required=True, help="output folder")
    parser.add_argument("--sync", default="auto", help="auto | none | FILE.json {camera: offset_frames}")
    parser.add_argument("--reference-camera", default=None, help="camera whose timeline is kept (default: the first)")
    parser.add_argument("--max-offset-s", type=float, default=None, help="largest offset searched (default 4 s)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")


def options_from_flags(args) -> dict:
    est = {}
    if args.reference_camera:
        est["reference_camera"] = args.reference_camera
    if args.max_offset_s is not None:
        est["max_offset_s"] = args.max_offset_s
    return {"sync": args.sync, "estimate": est, "overwrite": args.overwrite}


def cli(args) -> int:
    synced = main(args.scene, args.output, command_line_options(args, options_from_flags))
    print(f"synchronised scene: {synced}\noffsets: {args.output / 'sync.json'}")
    return 0


def run_conf(sync_conf: dict | None) -> dict:
    """The options of `run`'s sync step (``default_conf`` with sync "none"), checked."""
    conf = merge_options(sync_conf, {**default_conf, "sync": "none"}, "run: sync", option_constraints)
    timesync.check_conf(conf["estimate"])
    return conf


def run_step(scene_dir: Path, out_dir: Path, sync_conf: dict, overwrite: bool) -> tuple[Path, float | None]:
    """The step of `pme-sfm run`: (scene folder the later stages read, seconds or None). OUT/synced
    unless sync is none (run's default), reused when it exists and not ``overwrite``."""
    conf = run_conf(sync_conf)
    if conf["sync"] == "none":
        return Path(scene_dir), None
    synced = Path(out_dir) / "synced"
    if not overwrite and (Path(out_dir) / "sync.json").is_file() and synced.is_dir():
        logger.info("sync: %s exists, skipped (use --overwrite to redo)", Path(out_dir) / "sync.json")
        return synced, 0.0
    t0 = time.perf_counter()
    synced = main(scene_dir, out_dir, {**conf, "overwrite": True})
    return synced, time.perf_counter() - t0


def add_to_report(out_dir: Path) -> None:
    """report.json gains "sync": each camera's offset (frames, seconds), confidence and the method."""
    report_path, sync = Path(out_dir) / "report.json", read_sync_report(out_dir)
    if sync is None or not report_path.is_file():
        return
    report = json.loads(report_path.read_text())
    report["sync"] = {"reference_camera": sync["reference_camera"], "method": sync["method"],
                      "cameras": {c: {k: v for k, v in e.items() if k != "evidence"}
                                  for c, e in sync["cameras"].items()},
                      "warnings": sync["warnings"], "evidence": "sync.json, sync.png"}
    write_json(report_path, report)
