"""The options of `pme-sfm view` (``default_conf``, ``option_constraints``) and the one check for the Rerun SDK."""
from __future__ import annotations

from pathlib import Path

from pme_sfm.errors import InputError, StageError
from pme_sfm.options import BOOL, COUNT, TEXT, Items, Number, merge_options

RERUN_VERSION = "0.46.1"  # the version the viewer is tested with (setup.cfg extras)
INSTALL_HINT = (f"pme-sfm view needs the Rerun SDK: pip install -e \".[viewer]\" in the repository "
                f"(or pip install rerun-sdk=={RERUN_VERSION})")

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

FRAME = (Number(integer=True), None)   # one end of a frame range: a frame number or None (open)
option_constraints = {
    "output": (TEXT, None), "frames": (Items((FRAME, FRAME)), TEXT, None), "media": BOOL,
    "media_max_side_px": Number(16, None), "jpeg_quality": Number(1, 100, integer=True), "media_every": COUNT,
    "reprojection": BOOL, "min_score": Number(), "scene_points": BOOL, "progress": BOOL,
}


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
