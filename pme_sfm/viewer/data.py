"""What a recording shows, read and checked before anything is written: the model's cameras, the skeletons,
the reports, the scene (its poses, identities and media) and the background points."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.geometry import image_cam_from_world
from pme_sfm.skeleton import NUM_JOINTS
from pme_sfm.viewer.conf import merge_conf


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


def load_view_data(out_dir: str | Path, scene_dir: str | Path | None = None, conf: dict | None = None) -> ViewData:
    """Read and check an output folder (and optionally its scene) for the recording.

    Raises InputError naming the file: no model in OUT, a scene whose cameras do not match it,
    a frame range with no frame of the output.
    """
    conf = merge_conf(conf)
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise InputError(f"{out_dir}: output folder not found")
    model_cams, rec = _model_cameras(out_dir)
    skeletons = _read_skeletons(out_dir / "skeletons.jsonl")
    report, matching = _read_reports(out_dir)
    scene, identities = _read_scene(scene_dir, model_cams, out_dir)
    frames = _recorded_frames(skeletons, scene, conf["frames"], out_dir / "skeletons.jsonl", scene_dir)
    return ViewData(out_dir=out_dir, cameras=_view_cameras(model_cams, scene, conf), skeletons=skeletons,
                    frames=frames, report=report,
                    world_frame=report.get("frame", {}).get("world_frame", "camera"),
                    fps=_frame_rate(report, scene), scene=scene, identities=identities,
                    scene_points=_scene_points(out_dir, rec, scene) if conf["scene_points"] else None,
                    matching=matching)


def _read_skeletons(skeletons_path: Path) -> dict[int, dict[int, np.ndarray]]:
    """OUT/skeletons.jsonl ({} without it), each person's joints checked to be [17 x 3]."""
    from pme_sfm.scene import read_skeletons

    skeletons = read_skeletons(skeletons_path) if skeletons_path.is_file() else {}
    for f, people in skeletons.items():
        for pid, joints in people.items():
            if joints.shape != (NUM_JOINTS, 3):
                raise InputError(f"{skeletons_path}: frame {f}, person {pid}: {joints.shape[0]} joints of "
                                 f"{joints.shape[-1] if joints.ndim == 2 else '?'} coordinates, expected "
                                 f"{NUM_JOINTS} COCO-17 joints of 3")
    return skeletons


def _read_reports(out_dir: Path) -> tuple[dict, dict]:
    """OUT/report.json and OUT/matching.json ({} for a missing one); each must be a JSON object."""
    from pme_sfm.scene import load_json

    report_path = out_dir / "report.json"
    report = load_json(report_path, "the report of `pme-sfm run`") if report_path.is_file() else {}
    matching_path = out_dir / "matching.json"
    matching = load_json(matching_path, "the report of `pme-sfm match`") if matching_path.is_file() else {}
    if not isinstance(report, dict) or not isinstance(matching, dict):
        raise InputError(f"{report_path if not isinstance(report, dict) else matching_path}: expected a JSON object")
    return report, matching


def _read_scene(scene_dir: str | Path | None, model_cams: dict, out_dir: Path) -> tuple[object, dict]:
    """(the scene, checked against the model's cameras, and OUT/identities.jsonl), or (None, {}) without one."""
    from pme_sfm.scene import load_scene, read_identities

    if scene_dir is None:
        return None, {}
    scene = load_scene(scene_dir)
    _check_scene(scene, model_cams, Path(scene_dir))
    ids_path = out_dir / "identities.jsonl"
    identities = read_identities(ids_path) if ids_path.is_file() else {}
    return scene, identities


def _recorded_frames(skeletons: dict, scene, frame_range: list | None, skeletons_path: Path,
                     scene_dir: str | Path | None) -> list[int]:
    """The frames of the skeletons and the scene inside ``frame_range`` [first, end) (None: all), sorted;
    InputError when the range holds none of them."""
    all_frames = set(skeletons)
    if scene is not None:
        all_frames |= set(scene.frames)
    frames = sorted(all_frames)
    if frame_range is not None:
        first, end = frame_range
        frames = [f for f in frames if (first is None or f >= first) and (end is None or f < end)]
        if not frames:
            what = skeletons_path if scene is None else f"{skeletons_path} or {Path(scene_dir) / 'poses'}"
            span = f"frames {min(all_frames)}..{max(all_frames)}" if all_frames else "no frames"
            raise InputError(f"{what}: no frame in --frames {'' if first is None else first}:"
                             f"{'' if end is None else end} (the output has {span})")
    return frames


def _view_cameras(model_cams: dict, scene, conf: dict) -> dict[str, ViewCamera]:
    """The recorded cameras: the model's poses, the scene's intrinsics when given, the media and their scale."""
    cameras = {}
    for name, (cam, pose) in model_cams.items():
        if scene is not None:
            cam = scene.cameras[name]   # the user's intrinsics, exactly as given
        media = scene.media(name) if (scene is not None and conf["media"]) else None
        scale = min(1.0, float(conf["media_max_side_px"]) / max(cam.width, cam.height)) if media else 1.0
        cameras[name] = ViewCamera(name, cam, pose, scale, media)
    return cameras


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
        out[image.name] = (Camera(image.name, model, int(pc.width), int(pc.height), params),
                           image_cam_from_world(image))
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
    """The first image of a video or image sequence (None when it has none)."""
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
