"""Stage `pme-sfm init SCENE VIDEO...`: a scene folder from a few videos (phones, not a lab).

```
pme-sfm init SCENE VIDEO [VIDEO ...] [--camera-model PINHOLE] [--media symlink|copy]
                                     [--intrinsics-from FILE.toml|FILE.yml]
```
- Camera names are the videos' file names without extension; size and frame rate are read from
  the streams (the decoded frames' size, as detection sees them).
- cameras.json: ``{"cameras": {name: {"model", "width", "height", "fps"}}}`` with no ``params``:
  intrinsics unknown (``pme-sfm run --intrinsics unknown`` estimates them). With
  ``--intrinsics-from`` the intrinsics come from a Pose2Sim / aniposelib calibration TOML
  (``[cam_N]`` with ``name``, ``size``, ``matrix``, ``distortions``) or an OpenCV YAML
  (``camera_matrix``, ``distortion_coefficients``, ``image_width``, ``image_height``; one camera,
  or ``<name>_camera_matrix`` ... per camera): model OPENCV, params filled.
- The videos are never modified: SCENE/videos/<name>.<ext> are symbolic links to them (default) or
  copies (``--media copy``).
"""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np

from pme_sfm.atomic import atomic_dir, write_json
from pme_sfm.errors import InputError
from pme_sfm.options import BOOL, TEXT, Kind, OneOf, merge_options
from pme_sfm.scene import CAMERA_MODELS, VIDEO_EXTENSIONS, check_camera_name

logger = logging.getLogger(__name__)

default_conf = {
    "camera_model": "PINHOLE",   # COLMAP model written for unknown intrinsics
    "media": "symlink",          # symlink | copy: how the videos get into SCENE/videos/
    "intrinsics_from": None,     # a Pose2Sim / aniposelib TOML or OpenCV YAML with the intrinsics
    "overwrite": False,
}
option_constraints = {"camera_model": OneOf(tuple(CAMERA_MODELS)), "media": OneOf(("symlink", "copy")),
                      "intrinsics_from": (TEXT, Kind(Path), None), "overwrite": BOOL}


def _read_toml(path: Path) -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not a TOML file ({e})") from None


def read_intrinsics(path: str | Path) -> dict[str, dict]:
    """{camera name: {"K": 3x3, "dist": [k1, k2, p1, p2], "size": (w, h)}} from a Pose2Sim /
    aniposelib TOML or an OpenCV YAML calibration."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calibration file not found")
    out = {}
    if path.suffix.lower() == ".toml":
        data = _read_toml(path)
        for key, cam in data.items():
            if not isinstance(cam, dict) or "matrix" not in cam:
                continue
            try:
                K = np.array(cam["matrix"], float).reshape(3, 3)
                dist = [float(v) for v in cam.get("distortions", [0, 0, 0, 0])][:4]
                size = tuple(int(round(float(v))) for v in cam["size"]) if "size" in cam else None
            except (TypeError, ValueError) as e:
                raise InputError(f"{path}: [{key}]: expected matrix 3x3, distortions, size ({e})") from None
            out[str(cam.get("name", key))] = {"K": K, "dist": dist + [0.0] * (4 - len(dist)), "size": size}
    elif path.suffix.lower() in (".yml", ".yaml", ".xml"):
        import cv2

        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise InputError(f"{path}: OpenCV cannot read this calibration file")
        try:
            names = [n for n in fs.root().keys() if n.endswith("camera_matrix")]
            for n in names:
                prefix = n[: -len("camera_matrix")]
                K = fs.getNode(n).mat()
                d = fs.getNode(prefix + "distortion_coefficients").mat()
                w, h = fs.getNode(prefix + "image_width").real(), fs.getNode(prefix + "image_height").real()
                if K is None or K.shape != (3, 3):
                    raise InputError(f"{path}: {n} is not a 3x3 matrix")
                dist = [] if d is None else [float(v) for v in d.ravel()[:4]]
                out[prefix.rstrip("_") or "*"] = {"K": K.astype(float), "dist": dist + [0.0] * (4 - len(dist)),
                                                  "size": (int(w), int(h)) if w and h else None}
        finally:
            fs.release()
    else:
        raise InputError(f"{path}: expected a .toml (Pose2Sim / aniposelib) or .yml/.yaml (OpenCV) calibration")
    if not out:
        raise InputError(f"{path}: no camera intrinsics found")
    return out


def main(scene_dir: str | Path, videos: list[str | Path], config: dict | None = None) -> Path:
    """Write SCENE (cameras.json, videos/) from ``videos``. Returns SCENE."""
    from pme_sfm.detect.media import VideoMedia

    conf = merge_options(config, default_conf, "init", option_constraints)
    if conf["camera_model"] not in CAMERA_MODELS:
        raise InputError(f"init: unknown camera model {conf['camera_model']!r}; known: {sorted(CAMERA_MODELS)}")
    if conf["media"] not in ("symlink", "copy"):
        raise InputError(f"init: media must be symlink or copy, got {conf['media']!r}")
    scene_dir = Path(scene_dir)
    if not videos:
        raise InputError("init: give at least one video")
    cams: dict[str, dict] = {}
    sources: dict[str, Path] = {}
    for v in map(Path, videos):
        if v.suffix.lower() not in VIDEO_EXTENSIONS:
            raise InputError(f"{v}: not a video file (expected one of {list(VIDEO_EXTENSIONS)})")
        name = check_camera_name(v.stem, v)  # the file name becomes the camera name
        if name in cams:
            raise InputError(f"{v}: camera name {name!r} already taken by {sources[name]}")
        info = VideoMedia(v).info()
        cams[name] = {"model": conf["camera_model"], "width": info.width, "height": info.height}
        if info.fps:
            cams[name]["fps"] = round(float(info.fps), 6)
        sources[name] = v
    if conf["intrinsics_from"]:
        known = read_intrinsics(conf["intrinsics_from"])
        for name, cam in cams.items():
            k = known.get(name) or (known.get("*") if len(cams) == 1 or "*" in known else None)
            if k is None:
                raise InputError(f"{conf['intrinsics_from']}: no intrinsics for camera {name!r} "
                                 f"(cameras there: {sorted(known)})")
            K, (k1, k2, p1, p2) = k["K"], k["dist"][:4]
            if k["size"] and tuple(k["size"]) != (cam["width"], cam["height"]):
                logger.warning("%s: camera %s calibrated at %sx%s, the video is %dx%d; using the "
                               "calibration as it is", conf["intrinsics_from"], name, *k["size"],
                               cam["width"], cam["height"])
            cam["model"] = "OPENCV"
            cam["params"] = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), k1, k2, p1, p2]
    with atomic_dir(scene_dir, overwrite=conf["overwrite"], inputs=sources.values()) as tmp:
        write_json(tmp / "cameras.json", {"cameras": cams})
        (tmp / "videos").mkdir()
        for name, src in sources.items():
            dst = tmp / "videos" / f"{name}{src.suffix.lower()}"
            if conf["media"] == "copy":
                shutil.copy2(src, dst)
            else:
                os.symlink(src.resolve(), dst)
    logger.info("scene %s: %d cameras (%s), videos %s; intrinsics %s", scene_dir, len(cams), ", ".join(cams),
                "copied" if conf["media"] == "copy" else "linked",
                "from " + str(conf["intrinsics_from"]) if conf["intrinsics_from"] else "unknown")
    return scene_dir


def add_arguments(parser) -> None:
    parser.add_argument("scene", type=Path, help="scene folder to create")
    parser.add_argument("videos", nargs="+", type=Path, help="one video per camera; names from the file names")
    parser.add_argument("--camera-model", default="PINHOLE", help="COLMAP camera model for unknown intrinsics")
    parser.add_argument("--media", choices=("symlink", "copy"), default="symlink",
                        help="link (default) or copy the videos into SCENE/videos/")
    parser.add_argument("--intrinsics-from", type=Path, default=None,
                        help="Pose2Sim / aniposelib TOML or OpenCV YAML with the cameras' intrinsics")
    parser.add_argument("--overwrite", action="store_true", help="replace SCENE if it exists")


def options_from_flags(args) -> dict:
    return {"camera_model": args.camera_model, "media": args.media,
            "intrinsics_from": str(args.intrinsics_from) if args.intrinsics_from else None,
            "overwrite": args.overwrite}


def cli(args) -> int:
    from pme_sfm.options import command_line_options

    out = main(args.scene, args.videos, command_line_options(args, options_from_flags))
    print(f"scene written: {out}")
    return 0
