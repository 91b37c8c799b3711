"""The recording: everything of a ``ViewData`` logged to a Rerun RecordingStream and written to an .rrd file.

``rerun`` is imported inside functions only.
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path

import numpy as np

from pme_sfm.errors import StageError
from pme_sfm.export.palette import identity_rgb
from pme_sfm.skeleton import COCO17_BONES
from pme_sfm.viewer.conf import merge_conf, require_rerun
from pme_sfm.viewer.data import ViewCamera, ViewData, load_view_data
from pme_sfm.viewer.layout import blueprint
from pme_sfm.viewer.summary import summary_markdown

logger = logging.getLogger(__name__)

UNMATCHED_CLASS_ID = 65535  # Rerun class ids are u16; identity -1 (unmatched detections) maps here


def main(out_dir: str | Path, scene_dir: str | Path | None = None, config: dict | None = None) -> Path:
    """Write the Rerun recording of ``out_dir`` (and of the views of ``scene_dir``, when given).
    Returns the .rrd path (``config["output"]``, default OUT/recording.rrd)."""
    return load_and_write(out_dir, scene_dir, merge_conf(config))[0]


def load_and_write(out_dir, scene_dir, conf: dict) -> tuple[Path, ViewData]:
    """Read and check OUT (and the scene), then write the recording; ``conf`` already merged. Returns
    (the .rrd path, the data recorded)."""
    require_rerun()
    tic = time.perf_counter()
    data = load_view_data(out_dir, scene_dir, conf)
    path = write_recording(data, conf["output"] or Path(out_dir) / "recording.rrd", conf)
    logger.info("view: recording written in %.1f s", time.perf_counter() - tic)
    return path, data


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


def log_recording(rec, data: ViewData, conf: dict) -> dict:
    """Log everything of ``data`` into the Rerun RecordingStream ``rec``. Returns counts for the log."""
    import rerun as rr

    counts = {"frames": len(data.frames), "cameras": len(data.cameras), "images": 0, "detections": 0,
              "skeletons": 0}
    rec.set_log_time_enabled(False)  # only the frame (and time) timelines: the recording is reproducible
    _log_world(rec, rr, data)
    _log_cameras(rec, rr, data)
    _log_floor_and_scene_points(rec, rr, data)
    # media first, one camera at a time (each video is decoded once, in order)
    if data.scene is not None and conf["media"]:
        for vc in data.cameras.values():
            if vc.media is not None and data.frames:
                counts["images"] += _log_media(rec, rr, data, vc, conf)
    _log_frames(rec, rr, data, conf, counts)
    return counts


def _set_time(rec, f: int, fps: float | None) -> None:
    """Frame ``f`` on the frame timeline (and on the seconds timeline when the frame rate is known)."""
    rec.set_time("frame", sequence=int(f))
    if fps:
        rec.set_time("time", duration=float(f) / fps)


def _log_world(rec, rr, data: ViewData) -> None:
    """The world's view coordinates, the identities' labels and colours, and the summary (all static)."""
    world_coords = rr.ViewCoordinates.RIGHT_HAND_Z_UP if data.world_frame == "floor" else rr.ViewCoordinates.RDF
    rec.log("world", world_coords, static=True)
    identities = _identities_in(data)
    rec.log("/", annotation_context(rr, identities), static=True)
    rec.log("summary", rr.TextDocument(summary_markdown(data), media_type=rr.MediaType.MARKDOWN), static=True)


def _log_cameras(rec, rr, data: ViewData) -> None:
    """Each camera's cam_from_world and pinhole (in Rerun pixels, scaled like its media); with a scene but no
    media, the image border."""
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


def _log_floor_and_scene_points(rec, rr, data: ViewData) -> None:
    """The floor grid (floor world frame only) and the background points (when the model has them)."""
    if data.world_frame == "floor":
        rec.log("world/floor", rr.LineStrips3D(floor_grid(data), colors=[90, 90, 90], radii=rr.Radius.ui_points(0.5)),
                static=True)
    if data.scene_points is not None:
        pts, cols = data.scene_points
        rec.log("world/scene_points", rr.Points3D(pts, colors=cols, radii=rr.Radius.ui_points(1.5)), static=True)


def _log_media(rec, rr, data: ViewData, vc: ViewCamera, conf: dict) -> int:
    """The camera's media frames over the recorded span as downscaled JPEGs; returns how many."""
    from pme_sfm.progress import bar

    name = vc.name
    span = (data.frames[-1] - data.frames[0]) // int(conf["media_every"]) + 1
    n = 0
    for f, image in bar(_media_frames(vc, data.frames, int(conf["media_every"])),
                        conf["progress"] and span >= 100, total=span, desc=f"{name} images",
                        unit="frame", leave=False):
        _set_time(rec, f, data.fps)
        rec.log(f"world/cameras/{name}/image",
                rr.EncodedImage(contents=_jpeg(image, vc.view_scale, conf["jpeg_quality"]),
                                media_type="image/jpeg"))
        n += 1
    return n


def _log_frames(rec, rr, data: ViewData, conf: dict, counts: dict) -> None:
    """Per recorded frame: the 3D people and, with a scene, each view's detections and reprojections; what was
    shown at the previous frame and is gone now is cleared."""
    from pme_sfm.progress import bar

    radius_2d = {n: max(1.5, max(vc.camera.width, vc.camera.height) * vc.view_scale / 250)
                 for n, vc in data.cameras.items()}
    shown: set[str] = set()   # entities with data at the previous frame: cleared when their person is gone
    for f in bar(data.frames, conf["progress"] and len(data.frames) >= 100, desc="recording", unit="frame",
                 leave=False):
        _set_time(rec, f, data.fps)
        now = _log_people(rec, rr, data.skeletons.get(f, {}), counts)
        if data.scene is not None:
            for name, vc in data.cameras.items():
                now |= _log_views(rec, rr, data, vc, f, conf, radius_2d[name], counts)
        for path in shown - now:
            rec.log(path, rr.Clear(recursive=False))
        shown = now


def _log_people(rec, rr, people: dict[int, np.ndarray], counts: dict) -> set:
    """Each person's 3D joints {id: [17 x 3]} and bones at the current frame; returns the entity paths logged."""
    now = set()
    for pid, joints in sorted(people.items()):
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
    return now


def _log_views(rec, rr, data: ViewData, vc: ViewCamera, f: int, conf: dict, radius: float, counts: dict) -> set:
    """Detections and reprojections of one camera at frame f; returns the entity paths logged."""
    logged = _log_detections(rec, rr, data, vc, f, conf, radius, counts)
    if conf["reprojection"]:
        logged |= _log_reprojection(rec, rr, data, vc, f, radius)
    return logged


def _log_detections(rec, rr, data: ViewData, vc: ViewCamera, f: int, conf: dict, radius: float,
                    counts: dict) -> set:
    """The scene's 2D people of one camera at frame f, coloured by identity (grey: unmatched)."""
    logged = set()
    s = vc.view_scale
    pf = data.scene.poses.get(vc.name, {}).get(f)
    if pf is None or not len(pf):
        return logged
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
    return logged


def _log_reprojection(rec, rr, data: ViewData, vc: ViewCamera, f: int, radius: float) -> set:
    """The 3D skeletons at frame f projected with the camera's full model (thin, lighter colours)."""
    logged = set()
    s = vc.view_scale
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


def _identities_in(data: ViewData) -> list[int]:
    """Every person id of the skeletons and of the matched detections, sorted."""
    ids = {int(p) for people in data.skeletons.values() for p in people}
    ids |= {int(i) for v in data.identities.values() for i in v if i >= 0}
    return sorted(ids)


def _class_id(identity: int) -> int:
    """Rerun's class id of an identity (u16; unmatched -1 maps to UNMATCHED_CLASS_ID)."""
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
    """The BGR image downscaled by ``scale`` (< 1) and encoded as JPEG."""
    import cv2

    if scale < 1.0:
        size = (max(1, int(round(image.shape[1] * scale))), max(1, int(round(image.shape[0] * scale))))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise StageError("OpenCV could not encode a JPEG image")
    return buf.tobytes()
