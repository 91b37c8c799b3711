"""Property-based tests of every reader of user files: any input gives a valid result or an
``InputError`` whose one line names the file, never another exception.

The number of examples is bounded by the hypothesis profile (``HYPOTHESIS_PROFILE``: "ci", the
default, or "thorough"), so the suite stays within minutes.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import string
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from pme_sfm import pipeline, skeleton
from pme_sfm.errors import InputError
from pme_sfm.matching import match_people
from pme_sfm.reconstruction import reconstruct
from pme_sfm.scene import (CAMERA_MODELS, MAX_IMAGE_SIDE_PX, check_identities, load_scene, read_cameras,
                           read_identities, read_openpose_json)

settings.register_profile("ci", max_examples=60, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.register_profile("thorough", max_examples=1000, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

# JSON as a hostile user writes it: every type, huge and non-finite numbers, odd strings, nesting.
numbers = st.one_of(st.integers(min_value=-10**30, max_value=10**30), st.just(10**400),
                    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0, -1, 1e300, 1e-300]))
scalars = st.one_of(st.none(), st.booleans(), numbers, st.text(max_size=8))
json_values = st.recursive(scalars, lambda children: st.one_of(
    st.lists(children, max_size=4), st.dictionaries(st.text(max_size=6), children, max_size=4)), max_leaves=12)
names = st.one_of(st.text(max_size=10), st.sampled_from(["..", ".", "../../x", "a/b", "a\x00b", "cam 0", "é相机", " a",
                                                         "C:\\x", ".hidden", "", "\n"]))


def _write(path: Path, text: str | bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    return path


def _dump(obj) -> str:
    return json.dumps(obj, allow_nan=True, default=str)


def accepted(read, *args, names: Path):
    """``read(*args)``, or None when it raised an InputError whose one line names ``names``
    (any other exception fails the test); counts both outcomes in hypothesis' statistics."""
    try:
        result = read(*args)
    except InputError as e:
        assert str(names) in str(e) and "\n" not in str(e), str(e)
        event("refused with InputError")
        return None
    event("accepted")
    return result


def _fresh(tmp_path: Path, name: str) -> Path:
    folder = tmp_path / name
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    return folder


# ----------------------------------------------------------------------------- cameras.json

camera_entries = st.one_of(json_values, st.fixed_dictionaries({
    "model": st.one_of(st.sampled_from(sorted(CAMERA_MODELS)), json_values),
    "width": st.one_of(st.integers(-5, 70000), numbers, st.text(max_size=5), st.booleans()),
    "height": st.one_of(st.integers(-5, 70000), numbers, st.text(max_size=5)),
    "params": st.one_of(st.lists(st.one_of(numbers, st.floats(-2000, 5000), st.booleans()), max_size=13),
                        json_values)}))
plausible_cameras = st.builds(
    lambda model, w, h, f, k: {"model": model, "width": w, "height": h, "params": [
        {"f": f, "fx": f, "fy": f * 1.01, "cx": w / 2, "cy": h / 2}.get(n, k) for n in CAMERA_MODELS[model]]},
    st.sampled_from(sorted(CAMERA_MODELS)), st.integers(1, 70000), st.integers(1, 5000),
    st.floats(-10, 2e6), st.floats(-200, 200))
camera_entries = st.one_of(plausible_cameras, camera_entries)
cameras_files = st.one_of(
    st.dictionaries(st.sampled_from(["cam0", "cam_1", "é相机", "view-2"]), plausible_cameras, min_size=1,
                    max_size=3).map(lambda c: _dump({"cameras": c})),
    st.binary(max_size=64),
    json_values.map(_dump),
    st.dictionaries(names, camera_entries, max_size=3).map(lambda c: _dump({"cameras": c})),
    st.lists(st.tuples(names, camera_entries), max_size=3).map(  # repeated keys, as JSON allows
        lambda pairs: '{"cameras": {' + ", ".join(f"{json.dumps(n)}: {_dump(e)}" for n, e in pairs) + "}}"))


@given(content=cameras_files)
def test_cameras_json_gives_cameras_or_one_line(tmp_path, content):
    path = _write(_fresh(tmp_path, "cam") / "cameras.json", content)
    cameras = accepted(read_cameras, path, names=path)
    for name, cam in (cameras or {}).items():
        # a camera name stays a plain file name inside any folder
        assert (path.parent / name).resolve().parent == path.parent.resolve() and "/" not in name
        assert np.isfinite(cam.params).all() and 1 <= cam.width <= MAX_IMAGE_SIDE_PX
        assert 1 <= cam.height <= MAX_IMAGE_SIDE_PX and cam.K[0, 0] > 0 and cam.K[1, 1] > 0


# ----------------------------------------------------------------------------- pose JSON

keypoint_values = st.one_of(st.floats(-100, 2000), numbers, st.booleans(), st.none(), st.text(max_size=3))
people = st.one_of(json_values, st.fixed_dictionaries(
    {"pose_keypoints_2d": st.one_of(st.integers(0, 80).flatmap(lambda n: st.lists(keypoint_values, min_size=n, max_size=n)),
                                    st.sampled_from([3 * 17, 3 * 18, 3 * 25]).flatmap(
                                        lambda n: st.lists(st.floats(-100, 2000), min_size=n, max_size=n)),
                                    json_values)},
    optional={"feature": st.one_of(st.lists(st.one_of(st.floats(-1, 1), numbers), max_size=4), json_values)}))
plausible_people = st.builds(
    lambda n, xy, score, feat: {"pose_keypoints_2d": [v for i in range(n) for v in (xy[0] + i, xy[1] + i, score)],
                                **({"feature": feat} if feat else {})},
    st.sampled_from([17, 18, 25]), st.tuples(st.floats(-2000, 3000), st.floats(-2000, 3000)),
    st.one_of(st.floats(0, 1), st.floats(-1, 2)), st.lists(st.floats(-1, 1), max_size=3))
people = st.one_of(plausible_people, plausible_people, people)
pose_files = st.one_of(st.binary(max_size=64), json_values.map(_dump),
                       st.lists(people, max_size=4).map(lambda p: _dump({"people": p})))


@given(content=pose_files)
def test_pose_file_gives_people_or_one_line(tmp_path, content):
    path = _write(_fresh(tmp_path, "pose") / "frame_000003.json", content)
    frame = accepted(read_openpose_json, path, names=path)
    if frame is None:
        return
    assert frame.keypoints.shape == (len(frame), skeleton.NUM_JOINTS, 3)
    assert np.isfinite(frame.keypoints).all() and (frame.keypoints[..., 2] >= 0).all()
    assert frame.features is None or (np.isfinite(frame.features).all() and len(frame.features) == len(frame))


SCENE_CAMERAS = {"cameras": {"cam0": {"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 500, 320, 240]},
                             "cam1": {"model": "OPENCV", "width": 640, "height": 480,
                                      "params": [500, 500, 320, 240, 0.01, 0, 0, 0]}}}


@given(files=st.lists(st.tuples(st.sampled_from(["cam0", "cam1", "ghost"]),
                                st.one_of(st.sampled_from(["f_1.json", "f_01.json", "x.json", "9" * 30 + ".json",
                                                           "f_2.json"]), st.text(string.ascii_letters + "_0123", max_size=6)
                                          .map(lambda s: s + ".json")),
                                pose_files), max_size=4))
def test_scene_folder_gives_a_scene_or_one_line(tmp_path, files):
    root = _fresh(tmp_path, "scene")
    _write(root / "cameras.json", json.dumps(SCENE_CAMERAS))
    for cam, name, content in files:
        _write(root / "poses" / cam / name, content)
    scene = accepted(load_scene, root, names=root)
    for per_cam in (scene.poses.values() if scene else ()):
        for pf in per_cam.values():
            assert np.isfinite(pf.keypoints).all()


# ----------------------------------------------------------------------------- identities.jsonl

identity_rows = st.one_of(st.text(max_size=20), json_values.map(_dump), st.fixed_dictionaries({
    "camera": st.one_of(st.sampled_from(["cam0", "cam1", "ghost"]), json_values),
    "frame": st.one_of(st.integers(-2, 4), numbers, json_values),
    "ids": st.one_of(st.lists(st.one_of(st.integers(-3, 5), numbers), max_size=3), json_values)}).map(_dump))


@given(rows=st.lists(identity_rows, max_size=5))
def test_identities_file_gives_ids_or_one_line(tmp_path, rows):
    root = _fresh(tmp_path, "ids")
    _write(root / "cameras.json", json.dumps(SCENE_CAMERAS))
    _write(root / "poses" / "cam0" / "000001.json", json.dumps(
        {"people": [{"pose_keypoints_2d": [100.0, 100.0, 0.9] * 17}]}))
    path = _write(root / "identities.jsonl", "\n".join(rows))
    ids = accepted(lambda: check_identities(path, read_identities(path), load_scene(root)) or read_identities(path),
                   names=path)
    assert ids is None or all(v.dtype.kind == "i" and (v >= -1).all() for v in ids.values())


# ----------------------------------------------------------------------------- --config files

def _stage_options(stage_defaults: dict):
    keys = st.one_of(st.sampled_from(sorted(stage_defaults)), st.text(max_size=5))
    return st.dictionaries(keys, json_values, max_size=3)


config_files = st.one_of(st.binary(max_size=40), json_values.map(_dump), st.fixed_dictionaries({}, optional={
    "match": st.one_of(_stage_options(match_people.default_conf), json_values),
    "reconstruct": st.one_of(_stage_options(reconstruct.default_conf), json_values),
    "detect": json_values, "overlays": json_values}).map(_dump))


@given(content=config_files)
def test_config_file_gives_options_or_one_line(tmp_path, content):
    path = _write(_fresh(tmp_path, "config") / "run.json", content)
    conf = accepted(lambda: pipeline.merge_conf(pipeline.read_run_config(path)), names=path)
    # what is accepted is finite wherever it is a number
    for stage in (("match", "reconstruct") if conf else ()):
        for value in conf[stage].values():
            if isinstance(value, float):
                assert math.isfinite(value)


# ----------------------------------------------------------------------------- COLMAP models (merge)

@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    """The binary files of a real (small) COLMAP model."""
    import pycolmap

    folder = tmp_path_factory.mktemp("model")
    rec = pycolmap.Reconstruction()
    rec.add_camera(pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50, 50, 32, 24], camera_id=1))
    for i in range(5):
        rec.add_point3D(np.array([i, 0.0, 1.0]), pycolmap.Track(), np.zeros(3, np.uint8))
    rec.write_binary(str(folder))
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@settings(max_examples=12)
@given(which=st.sampled_from(["cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"]),
       cut=st.integers(0, 200), flips=st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), max_size=6),
       garbage=st.binary(max_size=32))
def test_colmap_model_for_merge_gives_a_model_or_one_line(tmp_path, small_model, which, cut, flips, garbage):
    from pme_sfm.export.merge_models import read_model

    folder = _fresh(tmp_path, "model")
    for name, data in small_model.items():
        if name == which:
            data = bytearray(data[:max(len(data) - cut, 0)] + garbage)
            for pos, value in flips:
                if pos < len(data):
                    data[pos] = value
        _write(folder / name, bytes(data))
    import pycolmap

    model = accepted(read_model, folder, names=folder)
    assert model is None or isinstance(model, pycolmap.Reconstruction)


@given(items=st.lists(st.text(alphabet=st.sampled_from("ab.=1[]{}\" \\x"), max_size=12), max_size=4))
def test_set_items_give_options_or_one_line(items):
    """`--set` with anything typed: the nested options, or an InputError naming --set; never another error."""
    from pme_sfm.options import parse_set_items

    try:
        options = parse_set_items(items)
    except InputError as e:
        assert str(e).startswith("--set: ")
        return
    assert isinstance(options, dict)
