"""Unsynchronised synthetic cameras: per-camera time offsets and frame rates (pure numpy, no I/O).

Camera c's frame f is the world instant ``t = f / fps_c + offset_s[c]`` (the world time axis is the
reference camera's, cam 0, whose offset is 0 and whose rate is the scene's ``fps``). The people are
simulated at the scene's ``fps`` over every instant some camera sees, and each camera's view is
their motion interpolated at its own instants. GT frames (gt/joints3d.jsonl) are world frames at
the scene's ``fps``: the reference camera's frame numbers.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pme_sfm.errors import InputError
from pme_sfm.options import is_number


@dataclass
class CameraClock:
    fps: float
    offset_s: float
    num_frames: int

    @property
    def times_s(self) -> np.ndarray:
        return np.arange(self.num_frames) / self.fps + self.offset_s


def _per_camera(value, names: list[str], key: str, default: float) -> list[float]:
    """A per-camera option: a list (one per camera), an object {camera: v} or a number for all."""
    if value is None:
        return [default] * len(names)
    if is_number(value):
        return [float(value)] * len(names)
    if isinstance(value, list):
        if len(value) != len(names) or not all(is_number(v) for v in value):
            raise InputError(f"synth option {key!r} = {value!r}: expected {len(names)} numbers (one per camera)")
        return [float(v) for v in value]
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(names))
        if unknown or not all(is_number(v) for v in value.values()):
            raise InputError(f"synth option {key!r} = {value!r}: expected {{camera: number}} with cameras "
                             f"among {names}")
        return [float(value.get(n, default)) for n in names]
    raise InputError(f"synth option {key!r} = {value!r}: expected a list, an object or a number")


def camera_clocks(cfg: dict, names: list[str]) -> dict[str, CameraClock] | None:
    """Each camera's clock from ``camera_time_offsets_s`` and ``camera_fps``; None when all cameras
    run in step with the scene (today's synchronised scenes, generated exactly as before)."""
    offsets = _per_camera(cfg.get("camera_time_offsets_s"), names, "camera_time_offsets_s", 0.0)
    rates = _per_camera(cfg.get("camera_fps"), names, "camera_fps", float(cfg["fps"]))
    if any(r <= 0 for r in rates):
        raise InputError(f"synth option 'camera_fps' = {cfg.get('camera_fps')!r}: rates must be positive")
    if offsets[0] != 0 or rates[0] != float(cfg["fps"]):
        raise InputError("synth options camera_time_offsets_s / camera_fps: the first camera is the "
                         "reference (offset 0, the scene's fps)")
    if all(o == 0 for o in offsets) and all(r == float(cfg["fps"]) for r in rates):
        return None
    duration = cfg["num_frames"] / float(cfg["fps"])
    return {n: CameraClock(r, o, int(round(duration * r))) for n, o, r in zip(names, offsets, rates)}


def world_frames(clocks: dict[str, CameraClock], fps: float, num_frames: int) -> tuple[int, int]:
    """(first, count) of the world frames at ``fps`` that cover every camera's instants and the
    reference frames 0..num_frames-1."""
    lo = min([0.0] + [c.times_s[0] for c in clocks.values()])
    hi = max([(num_frames - 1) / fps] + [c.times_s[-1] for c in clocks.values()])
    first = int(np.floor(lo * fps)) - 1
    last = int(np.ceil(hi * fps)) + 1
    return first, last - first + 1


def interpolate(values: np.ndarray, first: int, fps: float, times_s: np.ndarray,
                angles: bool = False) -> np.ndarray:
    """``values`` [W x ...] at world frames first..first+W-1, linearly interpolated at ``times_s`` [N]."""
    if angles:
        values = np.unwrap(values, axis=0)
    pos = times_s * fps - first
    i0 = np.clip(np.floor(pos).astype(int), 0, len(values) - 2)
    a = (pos - i0).reshape(-1, *([1] * (values.ndim - 1)))
    return (1 - a) * values[i0] + a * values[i0 + 1]


@dataclass
class CameraView:
    """What one camera sees of the people, at its own frames [F_c x P ...]."""

    joints: np.ndarray
    heading_rad: np.ndarray
    head_yaw_rad: np.ndarray
    gait_phase_rad: np.ndarray
    capsules: tuple
    num_frames: int


def camera_views(clocks: dict[str, CameraClock] | None, names: list[str], joints: np.ndarray, motion,
                 statures_m: np.ndarray, world_first: int, fps: float, capsules) -> dict[str, CameraView]:
    """Per camera, the world motion (world frames world_first..) interpolated at its instants;
    without clocks every camera shares the world arrays (a synchronised scene)."""
    from pme_sfm.synth.people import body_capsules

    if clocks is None:
        v = CameraView(joints, motion.heading_rad, motion.head_yaw_rad, motion.gait_phase_rad, capsules,
                       len(joints))
        return {n: v for n in names}
    out = {}
    for n in names:
        t = clocks[n].times_s
        j = interpolate(joints, world_first, fps, t)
        out[n] = CameraView(j, interpolate(motion.heading_rad, world_first, fps, t, angles=True),
                            interpolate(motion.head_yaw_rad, world_first, fps, t, angles=True),
                            interpolate(motion.gait_phase_rad, world_first, fps, t, angles=True),
                            body_capsules(j, statures_m), len(t))
    return out


def gt_time_info(clocks: dict[str, CameraClock], reference: str) -> dict:
    """gt/info.json "time": the true offsets (seconds and camera frames) and rates."""
    return {"reference_camera": reference,
            "model": "camera frame f is reference time f / fps + offset_s",
            "fps": {n: c.fps for n, c in clocks.items()},
            "offset_s": {n: round(c.offset_s, 9) for n, c in clocks.items()},
            "offset_frames": {n: round(c.offset_s * c.fps, 6) for n, c in clocks.items()},
            "num_frames": {n: c.num_frames for n, c in clocks.items()}}


def write_camera_fps(cameras_json, fps: dict[str, float]) -> None:
    """Add each camera's ``fps`` to a written cameras.json (the readers ignore unknown keys)."""
    import json
    from pathlib import Path

    from pme_sfm.atomic import write_json

    path = Path(cameras_json)
    data = json.loads(path.read_text())
    for n, r in fps.items():
        data["cameras"][n]["fps"] = float(r)
    write_json(path, data)
