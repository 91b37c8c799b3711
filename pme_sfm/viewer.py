"""Look at a result: `pme-sfm view OUT` writes a Rerun recording of cameras, views and people over time.

The recording (``OUT/recording.rrd``) holds, on a ``frame`` timeline (and a ``time`` timeline in
seconds when the frame rate is known, see ``report.json["trc"]``):

```
world                                  view coordinates of the output's world frame (z up for the floor frame)
world/cameras/<camera>                 cam_from_world (Transform3D, metres) and the pinhole (intrinsics, image size)
world/cameras/<camera>/image           the camera's video frame or image (downscaled JPEG; with --scene and media)
world/cameras/<camera>/detections      2D joints and bones of the scene's poses, coloured by identity (grey: unmatched)
world/cameras/<camera>/reprojection    the 3D skeletons projected with the camera's calibration (thin, lighter)
world/people/<id>                      each identity's COCO-17 joints (keypoint_ids = joint index) and bones
world/scene_points                     background SIFT points (when the model has them)
world/floor                            a 1 m grid at z = 0 (floor world frame only)
summary                                the run's report: cameras, errors, scale and how it was found
```

2D positions are in Rerun's pixel convention (the top-left pixel spans [0, 1], as COLMAP's),
multiplied by the camera's ``view scale`` (< 1 when its media are downscaled; the pinhole is
scaled alike, so 3D and 2D stay consistent). The pinhole has no distortion, the 2D overlays do:
they are the pose files' pixels and the full camera model's projections.

``rerun`` (the rerun-sdk package, ``pip install -e ".[viewer]"``) is imported inside functions only;
everything else in pme_sfm works without it.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError, StageError
from pme_sfm.options import BOOL, COUNT, TEXT, Items, Number, merge_options
from pme_sfm.export.palette import identity_rgb
from pme_sfm.skeleton import COCO17_BONES, NUM_JOINTS

logger = logging.getLogger(__name__)

RERUN_VERSION = "0.46.1"  # the version the viewer is tested with (setup.cfg extras)
INSTALL_HINT = (f"pme-sfm view needs the Rerun SDK: pip install -e \".[viewer]\" in the repository "
                f"(or pip install rerun-sdk=={RERUN_VERSION})")
UNMATCHED_CLASS_ID = 65535  # Rerun class ids are u16; identity -1 (unmatched detections) maps here

default_conf = {
    "output": None,             # the .rrd file to write; None = OUT/recording.rrd
    "frames": None,             # [first, end) frame range to record (end excluded, either may be None); None = all
    "media": True,              # log the cameras' video frames / images when the scene has media
    "media_max_side_px": 480,   # downscale media so their longer side is at most this (keeps long videos small)
    "jpeg_quality": 75,         # JPEG quality of the logged media (1..100)
    "media_every": 1,           # log every n-th media frame (the overlays are logged at every frame)
    "reprojection": True,       # project the 3D skeletons into each camera
    "min_score": 0.2,           # 2D joints with a lower detector score are not drawn
    "scene_points": True,       # log the model's background SIFT points (when it has them)
    "progress": True,           # a progress bar over frames for long recordings
}


# ----------------------------------------------------------------------------- what is recorded

@dataclass
class ViewCamera:
    """A registered camera as recorded: pose, intrinsics (OpenCV pixels) and the scale of its 2D view."""

    name: str
    camera: object                 # pme_sfm.scene.Camera
    cam_from_world: tuple[np.ndarray, np.ndarray]
    view_scale: float = 1.0        # recorded 2D pixels = (OpenCV pixels + 0.5) * view_scale
    media: Path | None = None


@dataclass
class ViewData:
    """Everything the recording shows, read and checked before anything is written."""

    out_dir: Path
    cameras: dict[str, ViewCamera]
    skeletons: dict[int, dict[int, np.ndarray]]          # {frame: {id: [17 x 3]}} world frame, metres
    frames: list[int]                                    # the recorded frames, sorted
    report: dict
    world_frame: str = "camera"
    fps: float | None = None                             # None: no seconds timeline
    scene: object = None                                 # pme_sfm.scene.Scene or None
    identities: dict = field(default_factory=dict)       # {(camera, frame): [P] ids}
    scene_points: tuple[np.ndarray, np.ndarray] | None = None   # points [N x 3], RGB [N x 3]
    matching: dict = field(default_factory=dict)


def require_rerun():
    """The rerun module, or StageError with the one line that says how to install it."""
    try:
        import rerun as rr
    except ImportError:
        raise StageError(INSTALL_HINT) from None
    return rr


def parse_frames(text: str | None) -> list | None:
    """``--frames A:B`` -> [A, B] (B excluded; either side may be empty: "100:" or ":50")."""
    if text is None:
        return None
    first, sep, end = str(text).partition(":")
    try:
        if not sep:
            raise ValueError
        out = [int(first) if first.strip() else None, int(end) if end.strip() else None]
    except ValueError:
        raise InputError(f"--frames: expected FIRST:END (frame numbers, END excluded), got {text!r}") from None
    if out[0] is not None and out[1] is not None and out[1] <= out[0]:
        raise InputError(f"--frames {text}: END must be larger than FIRST")
    return out


def _model_cameras(out_dir: Path) -> tuple[dict[str, tuple[object, tuple[np.ndarray, np.ndarray]]], object]:
    """({camera: (pme_sfm Camera in OpenCV pixels, (R, t) cam_from_world)} of OUT/sparse/0's registered
    images, the pycolmap Reconstruction)."""
    from pme_sfm.scene import CAMERA_MODELS, Camera

    sparse = out_dir / "sparse" / "0"
    if not (sparse / "images.bin").is_file() and not (sparse / "images.txt").is_file():
        raise InputError(f"{sparse}: no COLMAP model here; run `pme-sfm run SCENE -o {out_dir}` first")
    from pme_sfm.export.merge_models import read_model

    rec = read_model(sparse)  # a corrupt model is one line, read first in a child with limits
    out = {}
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        pc = rec.camera(image.camera_id)
        model = pc.model.name
        if model not in CAMERA_MODELS:
            raise InputError(f"{sparse}: camera model {model} of image {image.name!r} is not supported")
        params = np.asarray(pc.params, float).copy()
        names = CAMERA_MODELS[model]
        params[names.index("cx")] -= 0.5   # COLMAP -> OpenCV pixel convention
        params[names.index("cy")] -= 0.5
        m = image.cam_from_world().matrix()
        out[image.name] = (Camera(image.name, model, int(pc.width), int(pc.height), params),
                           (m[:, :3].copy(), m[:, 3].copy()))
    if not out:
        raise InputError(f"{sparse}: the model has no registered camera")
    return out, rec


def _scene_points(out_dir: Path, rec, scene) -> tuple[np.ndarray, np.ndarray] | None:
    """Background SIFT points of the model (rows marked (-1, -1, -1) in keypoints_index.npz),
    coloured from each camera's first media frame when the scene has media, else the model's colours;
    statistical outliers removed as in scene_points.ply."""
    from pme_sfm.export.pointcloud import clean_points, model_scene_points

    index = out_dir / "keypoints_index.npz"
    if not index.is_file():
        return None
    try:
        with np.load(index) as data:
            offsets = {}
            for cam in [str(c) for c in data["cameras"]]:
                keys = np.asarray(data[f"keys_{cam}"]).reshape(-1, 3)
                offsets[cam] = int(np.argmax((keys >= 0).any(axis=1))) if (keys >= 0).any() else len(keys)
    except Exception as e:  # not an npz, a missing array, a wrong shape: numpy and zipfile raise many types
        raise InputError(f"{index}: expected `cameras` and `keys_<camera>` [N x 3] arrays "
                         f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not any(offsets.values()):
        return None
    images = {}
    if scene is not None:
        for cam in offsets:
            media = scene.media(cam) if cam in scene.cameras else None
            frame = _first_frame(media) if media is not None else None
            if frame is not None:
                images[cam] = frame
    pts, cols = model_scene_points(rec, offsets, images or None)
    if not len(pts):
        return None
    if not images and not np.asarray(cols).any():
        cols = np.full((len(pts), 3), 200, np.uint8)  # the model has no colours: light grey
    return clean_points(pts, cols, outlier_std=2.0)


def _first_frame(media: Path) -> np.ndarray | None:
    from pme_sfm.detect.media import open_media

    for _, image in open_media(media).frames(max_frames=1):
        return image
    return None


def _check_scene(scene, model_cams: dict, scene_dir: Path) -> None:
    """The scene must hold the model's cameras with the same image sizes."""
    cameras_json = Path(scene_dir) / "cameras.json"
    missing = sorted(set(model_cams) - set(scene.cameras))
    if missing:
        raise InputError(f"{cameras_json}: the model's camera(s) {missing} are not in this scene "
                         f"(scene cameras: {sorted(scene.cameras)}); is --scene the scene of this output?")
    for name, (cam, _) in model_cams.items():
        sc = scene.cameras[name]
        if (sc.width, sc.height) != (cam.width, cam.height):
            raise InputError(f"{cameras_json}: camera {name!r} is {sc.width}x{sc.height} but "
                             f"{cam.width}x{cam.height} in the model; is --scene the scene of this output?")


def _frame_rate(report: dict, scene) -> float | None:
    """The frame rate when it is known (an option or the videos' rate), else None."""
    trc = report.get("trc", {})
    if trc.get("fps") and trc.get("fps_source") in ("option", "videos"):
        return float(trc["fps"])
    if scene is not None:
        from pme_sfm.detect.media import open_media

        rates = {round(float(r), 3) for cam in scene.cameras if (p := scene.media(cam)) is not None and p.is_file()
                 and (r := open_media(p).info().fps)}
        if len(rates) == 1:
            return rates.pop()
    return None


def load_view_data(out_dir: str | Path, scene_dir: str | Path | None = None, conf: dict | None = None) -> ViewData:
    """Read and check an output folder (and optionally its scene) for the recording.

    Raises InputError naming the file: no model in OUT, a scene whose cameras do not match it,
    a frame range with no frame of the output.
    """
    from pme_sfm.scene import load_json, load_scene, read_identities, read_skeletons

    conf = merge_conf(conf)
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError(f"{out_dir}: output folder not found")
    model_cams, rec = _model_cameras(out_dir)
    skeletons_path = out_dir / "skeletons.jsonl"
    skeletons = read_skeletons(skeletons_path) if skeletons_path.is_file() else {}
    for f, people in skeletons.items():
        for pid, joints in people.items():
            if joints.shape != (NUM_JOINTS, 3):
                raise InputError(f"{skeletons_path}: frame {f}, person {pid}: {joints.shape[0]} joints of "
                                 f"{joints.shape[-1] if joints.ndim == 2 else '?'} coordinates, expected "
                                 f"{NUM_JOINTS} COCO-17 joints of 3")
    report_path = out_dir / "report.json"
    report = load_json(report_path, "the report of `pme-sfm run`") if report_path.is_file() else {}
    matching_path = out_dir / "matching.json"
    matching = load_json(matching_path, "the report of `pme-sfm match`") if matching_path.is_file() else {}
    if not isinstance(report, dict) or not isinstance(matching, dict):
        raise InputError(f"{report_path if not isinstance(report, dict) else matching_path}: expected a JSON object")

    scene = None
    identities = {}
    if scene_dir is not None:
        scene = load_scene(scene_dir)
        _check_scene(scene, model_cams, Path(scene_dir))
        ids_path = out_dir / "identities.jsonl"
        if ids_path.is_file():
            identities = read_identities(ids_path)

    all_frames = set(skeletons)
    if scene is not None:
        all_frames |= set(scene.frames)
    frames = sorted(all_frames)
    rng = conf["frames"]
    if rng is not None:
        first, end = rng
        frames = [f for f in frames if (first is None or f >= first) and (end is None or f < end)]
        if not frames:
            what = skeletons_path if scene is None else f"{skeletons_path} or {Path(scene_dir) / 'poses'}"
            span = f"frames {min(all_frames)}..{max(all_frames)}" if all_frames else "no frames"
            raise InputError(f"{what}: no frame in --frames {'' if first is None else first}:"
                             f"{'' if end is None else end} (the output has {span})")

    cameras = {}
    for name, (cam, pose) in model_cams.items():
        if scene is not None:
            cam = scene.cameras[name]   # the user's intrinsics, exactly as given
        media = scene.media(name) if (scene is not None and conf["media"]) else None
        scale = min(1.0, float(conf["media_max_side_px"]) / max(cam.width, cam.height)) if media else 1.0
        cameras[name] = ViewCamera(name, cam, pose, scale, media)

    return ViewData(out_dir=out_dir, cameras=cameras, skeletons=skeletons, frames=frames, report=report,
                    world_frame=report.get("frame", {}).get("world_frame", "camera"),
                    fps=_frame_rate(report, scene), scene=scene, identities=identities,
                    scene_points=_scene_points(out_dir, rec, scene) if conf["scene_points"] else None,
                    matching=matching)


# ----------------------------------------------------------------------------- the recording

def summary_markdown(data: ViewData) -> str:
    """The run's summary as markdown: cameras, errors, scale and how it was found, frames."""
    r = data.report
    registered = r.get("cameras_registered", list(data.cameras))
    failed = r.get("cameras_not_registered", {})
    lines = ["# pme_sfm result", "", f"Output: `{data.out_dir}`", "",
             f"**Cameras registered: {len(registered)}/{len(registered) + len(failed)}** "
             f"({', '.join(registered)})"]
    lines += [f"- not registered: **{cam}**: {why}" for cam, why in failed.items()]
    if "mean_reprojection_error_px" in r:
        lines += ["", f"Mean reprojection error: {r['mean_reprojection_error_px']:.2f} px; "
                      f"3D points: {r.get('num_points3D')}; mapper: {r.get('mapper')}"]
    scale = r.get("scale", {})
    if "scale_factor" in r:
        factor = float(r["scale_factor"])
        lines += ["", f"**Metric scale** x{factor:.4g}, found by: {scale.get('method', '?')}"]
        detail = {k: v for k, v in scale.items()
                  if k != "method" and not k.endswith("model_units") and not isinstance(v, dict)}
        if detail:
            lines.append("- " + ", ".join(f"{k}: {v:.4g}" if isinstance(v, float) else f"{k}: {v}"
                                          for k, v in detail.items()))
        statures = scale.get("person_statures_model_units")
        if isinstance(statures, dict) and statures:
            lines.append("- statures from the legs: " + ", ".join(
                f"person {k} {float(v) * factor:.2f} m" for k, v in statures.items()))
    frame = r.get("frame", {})
    lines += ["", f"World frame: {data.world_frame}" + (f" (origin camera {frame['origin_camera']})"
                                                         if frame.get("origin_camera") else "")]
    if data.matching:
        counts = data.matching.get("counts", {})
        lines.append(f"Matching ({'+'.join(data.matching.get('cues', []))}): {counts.get('identities')} people, "
                     f"{counts.get('matched')} of {counts.get('detections')} detections matched")
    if data.frames:
        lines.append(f"Frames recorded: {data.frames[0]}..{data.frames[-1]} ({len(data.frames)})"
                     + (f" at {data.fps:g} fps" if data.fps else ""))
    if data.scene is None:
        lines += ["", "_No scene given (`--scene SCENE`): no views, detections or reprojections._"]
    return "\n".join(lines) + "\n"


def _identities_in(data: ViewData) -> list[int]:
    ids = {int(p) for people in data.skeletons.values() for p in people}
    ids |= {int(i) for v in data.identities.values() for i in v if i >= 0}
    return sorted(ids)


def _class_id(identity: int) -> int:
    return UNMATCHED_CLASS_ID if identity < 0 else int(identity)


def annotation_context(rr, identities: list[int]):
    """Labels and colours per identity (class id = person id) and the COCO-17 joint names, for hovering."""
    from pme_sfm.skeleton import COCO17_JOINTS as COCO17_NAMES

    keypoints = [rr.AnnotationInfo(id=j, label=name) for j, name in enumerate(COCO17_NAMES)]
    classes = [rr.ClassDescription(info=rr.AnnotationInfo(id=_class_id(i), label=f"person {i}",
                                                          color=identity_rgb(i)),
                                   keypoint_annotations=keypoints) for i in identities]
    classes.append(rr.ClassDescription(info=rr.AnnotationInfo(id=UNMATCHED_CLASS_ID, label="unmatched",
                                                              color=identity_rgb(-1)),
                                       keypoint_annotations=keypoints))
    return rr.AnnotationContext(classes)


def _bones(points: np.ndarray, ok: np.ndarray) -> list[np.ndarray]:
    """COCO-17 bones [2 x D] between joints that are both present."""
    return [points[[a, b]] for a, b in COCO17_BONES if ok[a] and ok[b]]


def floor_grid(data: ViewData, step_m: float = 1.0) -> list[np.ndarray]:
    """Lines of a grid at z = 0 covering the cameras and the people (floor world frame)."""
    pts = [np.asarray(-R.T @ t) for R, t in (c.cam_from_world for c in data.cameras.values())]
    pts += [j[np.isfinite(j).all(1)] for people in data.skeletons.values() for j in people.values()][:2000]
    xy = np.vstack([np.reshape(p, (-1, 3)) for p in pts])[:, :2]
    lo, hi = np.floor(xy.min(0) / step_m - 1) * step_m, np.ceil(xy.max(0) / step_m + 1) * step_m
    lines = [np.array([[x, lo[1], 0], [x, hi[1], 0]]) for x in np.arange(lo[0], hi[0] + 1e-9, step_m)]
    lines += [np.array([[lo[0], y, 0], [hi[0], y, 0]]) for y in np.arange(lo[1], hi[1] + 1e-9, step_m)]
    return lines


def blueprint(data: ViewData):
    """The layout: the 3D view and the summary on the left, one 2D view per camera on the right."""
    import rerun.blueprint as rrb

    left = rrb.Vertical(rrb.Spatial3DView(name="3D", origin="world"),
                        rrb.TextDocumentView(name="summary", origin="summary"), row_shares=[4, 1])
    time_panel = rrb.TimePanel(timeline="frame", fps=data.fps or 30.0, state="collapsed")
    if data.scene is None:
        return rrb.Blueprint(left, time_panel, collapse_panels=True)
    views = [rrb.Spatial2DView(name=name, origin=f"world/cameras/{name}", visual_bounds=rrb.VisualBounds2D(
        x_range=[0, vc.camera.width * vc.view_scale], y_range=[0, vc.camera.height * vc.view_scale]))
        for name, vc in data.cameras.items()]
    return rrb.Blueprint(rrb.Horizontal(left, rrb.Grid(*views), column_shares=[3, 2]), time_panel,
                         collapse_panels=True)


def _media_frames(cam: ViewCamera, frames: list[int], every: int):
    """Yield (frame, BGR image) of the camera's media for the recorded frame span."""
    from pme_sfm.detect.media import ImageSequence, open_media

    media = open_media(cam.media)
    lo, hi = frames[0], frames[-1]
    if isinstance(media, ImageSequence):
        picked = [f for f in media.files if lo <= f <= hi][::max(1, every)]
        for f in picked:
            yield f, media.read(media.files[f])
        return
    for f, image in media.frames():
        if f > hi:
            break
        if f >= lo and (f - lo) % max(1, every) == 0:
            yield f, image


def _jpeg(image: np.ndarray, scale: float, quality: int) -> bytes:
    import cv2

    if scale < 1.0:
        size = (max(1, int(round(image.shape[1] * scale))), max(1, int(round(image.shape[0] * scale))))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise StageError("OpenCV could not encode a JPEG image")
    return buf.tobytes()


def log_recording(rec, data: ViewData, conf: dict) -> dict:
    """Log everything of ``data`` into the Rerun RecordingStream ``rec``. Returns counts for the log."""
    import rerun as rr

    counts = {"frames": len(data.frames), "cameras": len(data.cameras), "images": 0, "detections": 0,
              "skeletons": 0}
    rec.set_log_time_enabled(False)  # only the frame (and time) timelines: the recording is reproducible
    world_coords = rr.ViewCoordinates.RIGHT_HAND_Z_UP if data.world_frame == "floor" else rr.ViewCoordinates.RDF
    rec.log("world", world_coords, static=True)
    identities = _identities_in(data)
    rec.log("/", annotation_context(rr, identities), static=True)
    rec.log("summary", rr.TextDocument(summary_markdown(data), media_type=rr.MediaType.MARKDOWN), static=True)

    centres = np.array([-R.T @ t for R, t in (c.cam_from_world for c in data.cameras.values())])
    extent = float(np.ptp(centres, axis=0).max()) if len(centres) > 1 else 1.0
    for name, vc in data.cameras.items():
        R, t = vc.cam_from_world
        cam, s = vc.camera, vc.view_scale
        K = cam.K.copy()
        K[:2, :] *= s
        K[:2, 2] = (cam.K[:2, 2] + 0.5) * s          # principal point in Rerun pixels
        path = f"world/cameras/{name}"
        rec.log(path, rr.Transform3D(translation=t, mat3x3=R, relation=rr.TransformRelation.ChildFromParent),
                static=True)
        rec.log(path, rr.Pinhole(image_from_camera=K, resolution=[cam.width * s, cam.height * s],
                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.08 * max(extent, 0.5)),
                static=True)
        if data.scene is not None and vc.media is None:   # no image to show: the image border instead
            rec.log(f"{path}/border", rr.Boxes2D(mins=[0, 0], sizes=[cam.width * s, cam.height * s],
                                                 colors=[110, 110, 110], radii=rr.Radius.ui_points(1.0)),
                    static=True)
    if data.world_frame == "floor":
        rec.log("world/floor", rr.LineStrips3D(floor_grid(data), colors=[90, 90, 90], radii=rr.Radius.ui_points(0.5)),
                static=True)
    if data.scene_points is not None:
        pts, cols = data.scene_points
        rec.log("world/scene_points", rr.Points3D(pts, colors=cols, radii=rr.Radius.ui_points(1.5)), static=True)

    def set_time(f):
        rec.set_time("frame", sequence=int(f))
        if data.fps:
            rec.set_time("time", duration=float(f) / data.fps)

    from pme_sfm.progress import bar

    # media first, one camera at a time (each video is decoded once, in order)
    if data.scene is not None and conf["media"]:
        for name, vc in data.cameras.items():
            if vc.media is None or not data.frames:
                continue
            span = (data.frames[-1] - data.frames[0]) // int(conf["media_every"]) + 1
            for f, image in bar(_media_frames(vc, data.frames, int(conf["media_every"])),
                                conf["progress"] and span >= 100, total=span, desc=f"{name} images",
                                unit="frame", leave=False):
                set_time(f)
                rec.log(f"world/cameras/{name}/image",
                        rr.EncodedImage(contents=_jpeg(image, vc.view_scale, conf["jpeg_quality"]),
                                        media_type="image/jpeg"))
                counts["images"] += 1

    radius_2d = {n: max(1.5, max(vc.camera.width, vc.camera.height) * vc.view_scale / 250)
                 for n, vc in data.cameras.items()}
    shown: set[str] = set()   # entities with data at the previous frame: cleared when their person is gone
    for f in bar(data.frames, conf["progress"] and len(data.frames) >= 100, desc="recording", unit="frame",
                 leave=False):
        set_time(f)
        now: set[str] = set()
        for pid, joints in sorted(data.skeletons.get(f, {}).items()):
            ok = np.isfinite(joints).all(axis=1)
            if not ok.any():
                continue
            path = f"world/people/{pid}"
            colour = identity_rgb(pid)
            rec.log(path, rr.Points3D(joints[ok], keypoint_ids=np.flatnonzero(ok), class_ids=_class_id(pid),
                                      colors=colour, radii=rr.Radius.ui_points(3.0), show_labels=False),
                    rr.LineStrips3D(_bones(joints, ok), colors=colour, radii=rr.Radius.ui_points(1.5)))
            now.add(path)
            counts["skeletons"] += 1
        if data.scene is not None:
            for name, vc in data.cameras.items():
                now |= _log_views(rec, rr, data, vc, f, conf, radius_2d[name], counts)
        for path in shown - now:
            rec.log(path, rr.Clear(recursive=False))
        shown = now
    return counts


def _log_views(rec, rr, data: ViewData, vc: ViewCamera, f: int, conf: dict, radius: float, counts: dict) -> set:
    """Detections and reprojections of one camera at frame f; returns the entity paths logged."""
    logged = set()
    s = vc.view_scale
    pf = data.scene.poses.get(vc.name, {}).get(f)
    if pf is not None and len(pf):
        ids = data.identities.get((vc.name, f))
        ids = np.full(len(pf), -1) if ids is None or len(ids) != len(pf) else np.asarray(ids)
        pos, kp_ids, cls, cols, strips, strip_cols = [], [], [], [], [], []
        for kp, pid in zip(pf.keypoints, ids):
            ok = kp[:, 2] >= conf["min_score"]
            if not ok.any():
                continue
            xy = (kp[:, :2] + 0.5) * s
            colour = identity_rgb(int(pid))
            pos.append(xy[ok])
            kp_ids.append(np.flatnonzero(ok))
            cls.append(np.full(ok.sum(), _class_id(int(pid))))
            cols.append(np.tile(colour, (ok.sum(), 1)))
            bones = _bones(xy, ok)
            strips += bones
            strip_cols += [colour] * len(bones)
        if pos:
            path = f"world/cameras/{vc.name}/detections"
            rec.log(path, rr.Points2D(np.vstack(pos), keypoint_ids=np.concatenate(kp_ids),
                                      class_ids=np.concatenate(cls), colors=np.vstack(cols), radii=radius,
                                      draw_order=20.0, show_labels=False),
                    rr.LineStrips2D(strips, colors=np.array(strip_cols, np.uint8).reshape(-1, 3),
                                    radii=radius * 0.5, draw_order=19.0))
            logged.add(path)
            counts["detections"] += len(pos)
    if conf["reprojection"]:
        R, t = vc.cam_from_world
        strips, strip_cols, pos, cols = [], [], [], []
        for pid, joints in sorted(data.skeletons.get(f, {}).items()):
            ok = np.isfinite(joints).all(axis=1)
            cam_pts = joints @ R.T + t
            ok &= cam_pts[:, 2] > 1e-6
            if not ok.any():
                continue
            xy = np.full((len(joints), 2), np.nan)
            xy[ok] = (vc.camera.project(cam_pts[ok]) + 0.5) * s
            colour = tuple(int(c + (255 - c) * 0.5) for c in identity_rgb(pid))   # lighter: the model's view
            bones = _bones(xy, ok)
            strips += bones
            strip_cols += [colour] * len(bones)
            pos.append(xy[ok])
            cols.append(np.tile(colour, (ok.sum(), 1)))
        if pos:
            path = f"world/cameras/{vc.name}/reprojection"
            rec.log(path, rr.Points2D(np.vstack(pos), colors=np.vstack(cols), radii=radius * 0.5, draw_order=22.0,
                                      show_labels=False),
                    rr.LineStrips2D(strips, colors=np.array(strip_cols, np.uint8).reshape(-1, 3),
                                    radii=radius * 0.25, draw_order=21.0))
            logged.add(path)
    return logged


def write_recording(data: ViewData, path: str | Path, conf: dict) -> Path:
    """Write the recording to ``path`` atomically (a temporary sibling, then os.replace)."""
    rr = require_rerun()
    from pme_sfm.atomic import remove_stale_temporaries

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path.parent, path.name)   # what a killed `view` left
    tmp = path.with_name(f".tmp-{path.name}-{os.getpid()}-rrd")   # atomic.py's naming: removable once we are gone
    rec = rr.RecordingStream("pme_sfm", recording_id=f"pme_sfm:{data.out_dir.resolve()}")
    try:
        rec.set_sinks(rr.FileSink(str(tmp)), default_blueprint=blueprint(data))
        counts = log_recording(rec, data, conf)
        rec.flush()
        rec.disconnect()   # closes the file and writes its footer
        os.replace(tmp, path)
    except BaseException:
        rec.disconnect()
        if tmp.exists():
            tmp.unlink()
        raise
    logger.info("recording: %s (%.1f MB; %d cameras, %d frames, %d images, %d skeletons, %d detections)",
                path, path.stat().st_size / 1e6, counts["cameras"], counts["frames"], counts["images"],
                counts["skeletons"], counts["detections"])
    return path


FRAME = (Number(integer=True), None)
option_constraints = {
    "output": (TEXT, None), "frames": (Items((FRAME, FRAME)), TEXT, None), "media": BOOL,
    "media_max_side_px": Number(16, None), "jpeg_quality": Number(1, 100, integer=True), "media_every": COUNT,
    "reprojection": BOOL, "min_score": Number(), "scene_points": BOOL, "progress": BOOL,
}


def merge_conf(config: dict | None) -> dict:
    """``config`` over ``default_conf``, checked (InputError for unknown keys or bad values)."""
    config = dict(config or {})
    if isinstance(config.get("output"), Path):
        config["output"] = str(config["output"])
    conf = merge_options(config, default_conf, "view", option_constraints)
    if isinstance(conf["frames"], str):
        conf["frames"] = parse_frames(conf["frames"])
    elif conf["frames"] is not None:
        conf["frames"] = [None if v is None else int(v) for v in conf["frames"]]
    if conf["output"] is not None and Path(conf["output"]).suffix != ".rrd":
        raise InputError(f"{conf['output']}: a recording file's name must end in .rrd")
    for key in ("jpeg_quality", "media_every"):
        conf[key] = int(conf[key])
    return conf


def main(out_dir: str | Path, scene_dir: str | Path | None = None, config: dict | None = None) -> Path:
    """Write the Rerun recording of ``out_dir`` (and of the views of ``scene_dir``, when given).
    Returns the .rrd path (``config["output"]``, default OUT/recording.rrd)."""
    return _write(out_dir, scene_dir, merge_conf(config))[0]


def _write(out_dir, scene_dir, conf: dict) -> tuple[Path, ViewData]:
    require_rerun()
    tic = time.perf_counter()
    data = load_view_data(out_dir, scene_dir, conf)
    path = write_recording(data, conf["output"] or Path(out_dir) / "recording.rrd", conf)
    logger.info("view: recording written in %.1f s", time.perf_counter() - tic)
    return path, data


# ----------------------------------------------------------------------------- showing it

def has_display() -> bool:
    """Whether a native window can open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def serve(path: str | Path, web_port: int = 9090, grpc_port: int = 9876, blueprint_=None):
    """Serve a recording to the web viewer on this machine; returns (web viewer address, recording stream).
    The servers run as long as the process and the returned stream do."""
    from urllib.parse import quote

    rr = require_rerun()
    from rerun.chunk import RrdReader

    rec = rr.RecordingStream("pme_sfm")
    try:
        sink = rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(grpc_port))
        rec.set_sinks(sink, default_blueprint=blueprint_)
        # Rerun's SDK has no bind address for the web viewer's HTTP server (it serves only the viewer's
        # files); the recording itself is served on 127.0.0.1 only.
        rr.serve_web_viewer(web_port=int(web_port), open_browser=False, connect_to=sink.uri)
    except RuntimeError as e:  # a port in use
        rec.disconnect()
        raise StageError(f"--serve: {e}; pick free ports with --port / --grpc-port ({path} is written)") from None
    rec.send_chunks(RrdReader(str(path)).stream())
    rec.flush()
    return f"http://localhost:{int(web_port)}/?url={quote(sink.uri, safe='')}", rec


def spawn(path: str | Path, blueprint_=None) -> None:
    """Open the recording in the native Rerun viewer (a separate process)."""
    rr = require_rerun()
    from rerun.chunk import RrdReader

    import shutil

    # the `rerun` command of rerun-sdk sits beside this Python (PATH may not hold the venv's bin/)
    beside = Path(sys.executable).parent / "rerun"
    exe = shutil.which("rerun") or (str(beside) if beside.is_file() else None)
    rec = rr.RecordingStream("pme_sfm")
    rr.spawn(executable_path=exe, default_blueprint=blueprint_, recording=rec)
    rec.send_chunks(RrdReader(str(path)).stream())
    rec.flush()
    rec.disconnect()


# ----------------------------------------------------------------------------- CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Write a Rerun recording of a result (OUT/recording.rrd): the registered cameras with their poses, "
        "the views' images and 2D people (with --scene), the 3D people per identity, the scene points and the "
        "run's summary, on a frame timeline. Open the file with `rerun OUT/recording.rrd`, or use --serve "
        "(web viewer on this machine) or --spawn (native viewer). Needs rerun-sdk: pip install -e \".[viewer]\".")
    parser.add_argument("output_dir", type=Path, metavar="OUT", help="output folder of `pme-sfm run` (sparse/0, "
                        "skeletons.jsonl, report.json)")
    parser.add_argument("--scene", type=Path, default=None,
                        help="the scene folder of that run: adds each view's media, detections (coloured by "
                             "identity) and the reprojected 3D skeletons")
    parser.add_argument("--frames", default=None, metavar="FIRST:END",
                        help="record only frames FIRST <= frame < END (e.g. 0:100, 50:) (default: all)")
    parser.add_argument("--save", type=Path, default=None, metavar="FILE.rrd",
                        help="where to write the recording (default: OUT/recording.rrd)")
    show = parser.add_mutually_exclusive_group()
    show.add_argument("--serve", action="store_true",
                      help="then serve it to the web viewer on localhost and print the address (Ctrl-C stops)")
    show.add_argument("--spawn", action="store_true",
                      help="then open it in the native Rerun viewer (needs a display)")
    parser.add_argument("--port", type=int, default=9090, help="web viewer port for --serve")
    parser.add_argument("--grpc-port", type=int, default=9876, help="port of the recording's server for --serve")
    parser.add_argument("--no-media", action="store_true", help="leave out the videos / images (smaller file)")
    parser.add_argument("--media-max-side", type=int, default=default_conf["media_max_side_px"], metavar="PX",
                        help="downscale media to this longer side")
    parser.add_argument("--every", type=int, default=default_conf["media_every"], metavar="N",
                        help="log every N-th media frame")


def view_config(args: argparse.Namespace) -> dict:
    return {"output": str(args.save) if args.save else None, "frames": parse_frames(args.frames),
            "media": not args.no_media, "media_max_side_px": args.media_max_side, "media_every": args.every}


def cli(args: argparse.Namespace) -> int:
    from pme_sfm.options import command_line_options

    path, data = _write(args.output_dir, args.scene, merge_conf(command_line_options(args, view_config)))
    return show(path, args.serve, args.spawn, args.port, args.grpc_port, data)


def show(path: Path, serve_: bool, spawn_: bool, port: int = 9090, grpc_port: int = 9876,
         data: ViewData | None = None) -> int:
    """After writing: serve (blocks until Ctrl-C), spawn, or tell how to open the file."""
    layout = blueprint(data) if data is not None else None
    if serve_:
        address, rec = serve(path, port, grpc_port, layout)
        print(f"web viewer: {address}", flush=True)   # the one line a user needs; logging may be quiet
        logger.info("serving %s; Ctrl-C stops", path)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            rec.disconnect()
            return 0
    if spawn_:
        if has_display():
            spawn(path, layout)
            return 0
        logger.warning("no display for the native viewer (DISPLAY is not set); open the file elsewhere with "
                       "`rerun %s`, or use --serve", path)
        return 0
    logger.info("open it with: rerun %s", path)
    return 0
