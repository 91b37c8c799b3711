"""What bad input and faults get (README, "What bad input and faults get"): one line naming the
file and what is wrong, exit code 2 (input) or 1 (environment, failed stage), nothing written
half-way, nothing outside OUT, no input modified or deleted, Ctrl-C ending a run at once."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pme_sfm import atomic, cli
from pme_sfm.errors import InputError
from pme_sfm.reconstruction import reconstruct

PME_SFM = [sys.executable, "-m", "pme_sfm"]


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    from pme_sfm.synth.synthesize import main as synthesize

    return synthesize(tmp_path_factory.mktemp("faults") / "scene", preset="default",
                      overrides={"num_cameras": 3, "num_people": 2, "num_frames": 20, "seed": 1})


def copy_scene(scene: Path, dst: Path) -> Path:
    shutil.copytree(scene, dst)
    shutil.rmtree(dst / "gt", ignore_errors=True)
    return dst


def tree(folder: Path) -> dict[str, int]:
    """Every file under ``folder`` with its modification time: to show nothing changed."""
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*"))}


def run_cli(argv, caplog) -> tuple[int, list[str]]:
    caplog.clear()
    code = cli.main(["-q", *map(str, argv)])
    return code, [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]


def edit_cameras(scene: Path, edit) -> None:
    path = scene / "cameras.json"
    data = json.loads(path.read_text())
    edit(data["cameras"])
    path.write_text(json.dumps(data))


def first_pose_file(scene: Path, camera: str = "cam0") -> Path:
    return sorted((scene / "poses" / camera).glob("*.json"))[0]


# ----------------------------------------------------------------------------- values that passed before

def _set_param(index, value):
    return lambda cams: cams["cam0"]["params"].__setitem__(index, value)


def _set(key, value):
    return lambda cams: cams["cam0"].__setitem__(key, value)


@pytest.mark.parametrize("edit, message", [
    (_set_param(0, 0), "focal length"),
    (_set_param(0, 1e308), "focal length"),
    (_set_param(0, -800.0), "focal length"),
    (_set_param(0, True), "finite numbers"),
    (_set_param(1, 10**400), "finite numbers"),
    (_set("width", "1920"), "width must be a whole number"),
    (_set("width", 1920.9), "width must be a whole number"),
    (_set("width", 10**6), "width must be a whole number"),
    (lambda cams: cams.__setitem__("../../../PWNED", dict(cams["cam0"])), "camera name"),
    (lambda cams: cams.__setitem__("a/b", dict(cams["cam0"])), "camera name"),
    (lambda cams: cams.__setitem__("nul\x00", dict(cams["cam0"])), "camera name"),
    (lambda cams: cams.__setitem__("", dict(cams["cam0"])), "camera name"),
])
def test_bad_camera_values_get_one_line(small_scene, tmp_path, caplog, edit, message):
    scene = copy_scene(small_scene, tmp_path / "scene")
    edit_cameras(scene, edit)
    before = tree(tmp_path)
    code, errors = run_cli(["run", scene, "-o", tmp_path / "out"], caplog)
    assert code == 2 and len(errors) == 1 and message in errors[0] and "cameras.json" in errors[0]
    assert tree(tmp_path) == before, "nothing written, nothing changed"


def test_width_given_as_1e400_is_refused(small_scene, tmp_path, caplog):
    scene = copy_scene(small_scene, tmp_path / "scene")
    text = (scene / "cameras.json").read_text()
    (scene / "cameras.json").write_text(text.replace('"width": ', '"width": 1e400, "w": ', 1))
    code, errors = run_cli(["match", scene, "-o", tmp_path / "out"], caplog)
    assert code == 2 and "cameras.json" in errors[0]


def test_duplicate_camera_keys_are_refused(small_scene, tmp_path, caplog):
    scene = copy_scene(small_scene, tmp_path / "scene")
    text = (scene / "cameras.json").read_text()
    entry = json.dumps(json.loads(text)["cameras"]["cam0"])
    (scene / "cameras.json").write_text(text.replace('{"cam0":', f'{{"cam0": {entry}, "cam0":', 1)
                                        if '{"cam0":' in text else text.replace('"cam0":', f'"cam0": {entry}, "cam0":', 1))
    code, errors = run_cli(["match", scene, "-o", tmp_path / "out"], caplog)
    assert code == 2 and "duplicate key" in errors[0] and "cam0" in errors[0]


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["people"][0]["pose_keypoints_2d"].__setitem__(0, 1e300), "far outside"),
    (lambda d: d["people"][0]["pose_keypoints_2d"].__setitem__(2, -0.5), "negative score"),
    (lambda d: d["people"][0]["pose_keypoints_2d"].__setitem__(0, True), "not finite numbers"),
    (lambda d: d["people"][0].pop("feature"), "carry no"),
    (lambda d: d.__setitem__("people", d["people"] * 600), "people in one frame"),
])
def test_bad_pose_values_get_one_line(small_scene, tmp_path, caplog, mutate, message):
    scene = copy_scene(small_scene, tmp_path / "scene")
    path = first_pose_file(scene)
    data = json.loads(path.read_text())
    if message == "carry no":  # one person without a feature: the whole file has none
        data["people"] = data["people"][:1]
    mutate(data)
    path.write_text(json.dumps(data))
    code, errors = run_cli(["match", scene, "-o", tmp_path / "out"], caplog)
    assert code == 2 and len(errors) == 1 and message in errors[0], errors
    assert "poses" in errors[0] and not (tmp_path / "out").exists()


def test_deeply_nested_json_and_huge_frame_numbers(small_scene, tmp_path, caplog):
    scene = copy_scene(small_scene, tmp_path / "scene")
    first_pose_file(scene).write_text("[" * 100_000 + "]" * 100_000)
    code, errors = run_cli(["match", scene, "-o", tmp_path / "out"], caplog)
    assert code == 2 and "nested too deeply" in errors[0]
    scene = copy_scene(small_scene, tmp_path / "scene2")
    shutil.copy(first_pose_file(scene), scene / "poses" / "cam0" / f"{2**64}.json")
    code, errors = run_cli(["match", scene, "-o", tmp_path / "out"], caplog)
    assert code == 2 and "above the limit" in errors[0]


@pytest.mark.parametrize("argv, message", [
    (["--stature-m", "inf"], "stature_m"),
    (["--stature-m", "-1.7"], "stature_m"),
    (["--fps", "nan"], "fps"),
    (["--camera-distance", "cam0", "cam1", "-2"], "camera_distance"),
])
def test_bad_flags_are_refused_before_any_work(small_scene, tmp_path, caplog, argv, message):
    code, errors = run_cli(["run", small_scene, "-o", tmp_path / "out", *argv], caplog)
    assert code == 2 and message in errors[0] and not (tmp_path / "out").exists()


@pytest.mark.parametrize("config, message", [
    ({"reconstruct": {"joint_noise_px": "three"}}, "joint_noise_px must be"),
    ({"match": {"geometric": {"ransac_threshold_px": -1}}}, "ransac_threshold_px"),
    ({"match": {"max_people_per_view": 0}}, "max_people_per_view"),
    ({"reconstruct": {"incremental_options": {"no_such_field": 1}}}, "not pycolmap options"),
])
def test_bad_config_files_are_refused_before_any_work(small_scene, tmp_path, caplog, config, message):
    path = tmp_path / "run.json"
    path.write_text(json.dumps(config))
    code, errors = run_cli(["run", small_scene, "-o", tmp_path / "out", "--config", path], caplog)
    assert code == 2 and message in errors[0] and not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- outputs and inputs

@pytest.fixture(scope="module")
def finished_run(small_scene, tmp_path_factory):
    from pme_sfm import pipeline

    out = tmp_path_factory.mktemp("run") / "out"
    pipeline.main(small_scene, out, {"overlays": False})
    return out


@pytest.mark.slow
def test_merge_onto_its_input_is_refused(finished_run, caplog):
    before = tree(finished_run)
    for argv in (["merge", finished_run, finished_run, "-o", finished_run, "--overwrite"],
                 ["merge", finished_run / "sparse" / "0", finished_run, "-o", finished_run.parent, "--overwrite"],
                 ["merge", finished_run, finished_run, "-o", finished_run / "sparse" / "0" / "x"]):
        code, errors = run_cli(argv, caplog)
        assert code == 2 and "input" in errors[0], errors
    assert tree(finished_run) == before, "the inputs are untouched"


@pytest.mark.slow
def test_a_folder_pme_sfm_did_not_write_is_never_replaced(finished_run, tmp_path, caplog):
    mine = tmp_path / "my_documents"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    for argv in (["merge", finished_run, finished_run, "-o", mine, "--overwrite"],
                 ["overlays", finished_run.parent, "-o", mine, "--overwrite"]):
        code, errors = run_cli(argv, caplog)
        assert code != 0
    assert (mine / "thesis.tex").read_text() == "years of work" and len(list(mine.iterdir())) == 1


def test_output_inside_the_scene_is_refused(small_scene, tmp_path, caplog):
    scene = copy_scene(small_scene, tmp_path / "scene")
    before = tree(scene)
    for out in (scene / "poses" / "cam0", scene, scene / "results"):
        code, errors = run_cli(["run", scene, "-o", out], caplog)
        assert code == 2 and "inside the input" in errors[0] or "is the input" in errors[0], errors
    assert tree(scene) == before


@pytest.mark.slow
def test_existing_outputs_are_refused_before_the_work(finished_run, small_scene, caplog):
    t0 = time.perf_counter()
    code, errors = run_cli(["reconstruct", small_scene, "--identities", finished_run / "identities.jsonl",
                            "-o", finished_run], caplog)
    assert code == 2 and "--overwrite" in errors[0]
    assert time.perf_counter() - t0 < 30  # refused up front, not after mapping


@pytest.mark.slow
def test_identities_of_another_scene_are_refused(finished_run, small_scene, tmp_path, caplog):
    bad = tmp_path / "ids.jsonl"
    rows = [json.loads(line) for line in (finished_run / "identities.jsonl").read_text().splitlines()]
    rows[0]["ids"].append(0)
    bad.write_text("\n".join(map(json.dumps, rows)))
    code, errors = run_cli(["reconstruct", small_scene, "--identities", bad, "-o", tmp_path / "out"], caplog)
    assert code == 2 and "ids but the scene's pose file has" in errors[0]


def test_stale_temporaries_of_dead_runs_are_removed(small_scene, tmp_path):
    from pme_sfm.matching import match_people

    out = tmp_path / "out"
    dead = 2**22 + 12345  # above Linux's default pid_max: no such process
    (tmp_path / f".tmp-out-{dead}-abc").mkdir()  # a killed atomic_dir of OUT
    alive = tmp_path / f".tmp-out-{os.getpid()}-keep"  # a running one: left alone
    alive.mkdir()
    match_people.main(small_scene, out, {"overwrite": True})
    (out / f".tmp-stage-{dead}-xyz").mkdir()  # a killed stage inside OUT
    match_people.main(small_scene, out, {"overwrite": True})
    names = {p.name for p in tmp_path.iterdir()} | {p.name for p in out.iterdir()}
    assert not any(str(dead) in n for n in names) and alive.exists()


# ----------------------------------------------------------------------------- degenerate scenes

def test_degenerate_joints_end_with_a_clear_error(small_scene, tmp_path, caplog):
    scene = copy_scene(small_scene, tmp_path / "scene")
    for path in (scene / "poses").rglob("*.json"):
        data = json.loads(path.read_text())
        for person in data["people"]:
            kp = np.array(person["pose_keypoints_2d"]).reshape(-1, 3)
            kp[:, :2] = 500.0
            person["pose_keypoints_2d"] = kp.ravel().tolist()
        path.write_text(json.dumps(data))
    t0 = time.perf_counter()
    code, errors = run_cli(["run", scene, "-o", tmp_path / "out"], caplog)
    assert code == 1 and "degenerate" in errors[0] and time.perf_counter() - t0 < 120
    assert not (tmp_path / "out" / "sparse").exists()


def cameras_of_two_scenes(tmp_path: Path, a: tuple[int, int], b: tuple[int, int], frames: int) -> Path:
    """A 2-camera scene whose cam0 comes from one synthetic scene and cam1 from another (people,
    seed each): two cameras that share no person."""
    from pme_sfm.synth.synthesize import main as synthesize

    cams, scene = {}, tmp_path / "scene"
    for cam, (people, seed) in (("cam0", a), ("cam1", b)):
        src = synthesize(tmp_path / f"src_{cam}", overrides={"num_cameras": 2, "num_people": people,
                                                              "num_frames": frames, "seed": seed})
        shutil.copytree(src / "poses" / cam, scene / "poses" / cam)
        cams[cam] = json.loads((src / "cameras.json").read_text())["cameras"][cam]
    (scene / "cameras.json").write_text(json.dumps({"cameras": cams}))
    return scene


def test_cameras_that_share_no_person_are_not_matched_or_registered(tmp_path, caplog):
    scene = cameras_of_two_scenes(tmp_path, (2, 1), (2, 7), frames=40)
    code, errors = run_cli(["run", scene, "-o", tmp_path / "out"], caplog)
    assert code == 1 and "no camera pair could be reconstructed" in errors[0]
    matching = json.loads((tmp_path / "out" / "matching.json").read_text())
    assert matching["counts"]["matched"] == 0 and matching["pair_support"]["cam0-cam1"] < 0.5
    assert not (tmp_path / "out" / "report.json").exists()


@pytest.mark.slow
def test_people_who_are_not_rigid_are_not_reported_as_a_reconstruction(tmp_path, caplog):
    """Two cameras from different scenes whose joints happen to fit an essential matrix (inlier
    ratio 0.79, so matching keeps them): the 'people' they give change their bone lengths by more
    than 100% over time, and reconstruct refuses the model."""
    scene = cameras_of_two_scenes(tmp_path, (1, 103), (2, 203), frames=60)
    code, errors = run_cli(["run", scene, "-o", tmp_path / "out"], caplog)
    assert code == 1 and "not rigid" in errors[0]
    assert json.loads((tmp_path / "out" / "matching.json").read_text())["pair_support"]["cam0-cam1"] > 0.35
    assert not (tmp_path / "out" / "report.json").exists() and not (tmp_path / "out" / "sparse").exists()


@pytest.mark.slow
def test_crowded_views_are_capped(small_scene, tmp_path):
    """A view with more people than max_people_per_view: its least confident stay unmatched."""
    from pme_sfm.matching import match_people

    scene = copy_scene(small_scene, tmp_path / "scene")
    path = first_pose_file(scene)
    data = json.loads(path.read_text())
    person = data["people"][0]
    weak = dict(person, pose_keypoints_2d=[v * (0.5 if i % 3 == 2 else 1) for i, v in
                                           enumerate(person["pose_keypoints_2d"])])
    data["people"] = data["people"] + [weak] * 300
    path.write_text(json.dumps(data))
    out = match_people.main(scene, tmp_path / "out", {"max_people_per_view": 20})
    frame = int(path.stem.split("_")[-1]) if "_" in path.stem else int(path.stem)
    ids = next(json.loads(line)["ids"] for line in out.read_text().splitlines()
               if json.loads(line)["camera"] == "cam0" and json.loads(line)["frame"] == frame)
    assert len(ids) == len(data["people"]) and all(i == -1 for i in ids[20:])
    report = json.loads((tmp_path / "out" / "matching.json").read_text())
    assert report["people_per_view_capped"]["detections_left_unmatched"] == len(data["people"]) - 20


# ----------------------------------------------------------------------------- faults of the environment

def _mount_tmpfs(folder: Path, options: str) -> bool:
    folder.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(folder)],
                          capture_output=True).returncode == 0


def _umount(folder: Path) -> None:
    subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def test_read_only_output_parent_gets_one_line(small_scene, tmp_path, caplog):
    parent = tmp_path / "readonly"
    if os.geteuid() != 0:
        parent.mkdir()
        parent.chmod(0o555)
    elif not _mount_tmpfs(parent, "ro,size=1m"):
        pytest.skip("root cannot be denied a write without a read-only mount, and mount is not permitted here")
    try:
        code, errors = run_cli(["match", small_scene, "-o", parent / "out"], caplog)
        assert code == 1 and len(errors) == 1 and str(parent / "out") in errors[0]
    finally:
        _umount(parent) if os.geteuid() == 0 else parent.chmod(0o755)


@pytest.mark.slow
def test_full_disk_gets_one_line_and_no_partial_outputs(small_scene, tmp_path, caplog):
    disk = tmp_path / "disk"
    if os.geteuid() != 0 or not _mount_tmpfs(disk, "size=400k"):
        pytest.skip("a small disk needs a tmpfs mount, which is not permitted here")
    try:
        code, errors = run_cli(["run", small_scene, "-o", disk / "out"], caplog)
        assert code == 1 and len(errors) == 1 and "full" in errors[0], errors
        left = {p.name for p in (disk / "out").iterdir()}
        assert not any(n.startswith(".tmp") for n in left) and "report.json" not in left
    finally:
        _umount(disk)


def _session_processes(sid: int) -> list[int]:
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid:
            pids.append(int(stat.parent.name))
    return pids


@pytest.mark.slow
@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_ctrl_c_during_mapping_ends_the_run_at_once(synth_scene, tmp_path, how):
    scene = synth_scene("default")
    out = tmp_path / "out"
    proc = subprocess.Popen([*PME_SFM, "run", str(scene), "-o", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 300
    while not list(out.glob(".tmp-stage-*/.work/run0")) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(out.glob(".tmp-stage-*/.work/run0")), "the mapper never started"
    time.sleep(0.3)
    t0 = time.monotonic()
    if how == "ctrl-c":
        os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole process group
    else:
        os.kill(proc.pid, signal.SIGTERM)  # `kill PID`: the parent only
    output = proc.communicate(timeout=30)[0].decode()
    assert proc.returncode == 130 and time.monotonic() - t0 < 5, output[-500:]
    assert "interrupted" in output.splitlines()[-1]
    assert sorted(p.name for p in out.iterdir()) == sorted([atomic.MARKER, "identities.jsonl", "matching.json"])
    for _ in range(100):  # the forkserver and its helpers see the parent gone and exit on their own
        if not _session_processes(proc.pid):
            break
        time.sleep(0.1)
    assert _session_processes(proc.pid) == [], "no process of the run is left"


@pytest.mark.slow
def test_mapper_time_limit_stops_the_run(synth_scene, tmp_path):
    from pme_sfm.matching import match_people

    scene = synth_scene("default")
    ids = match_people.main(scene, tmp_path / "ids")
    with pytest.raises(reconstruct.ReconstructionError, match="did not finish within 0.2 s"):
        reconstruct.main(scene, ids, tmp_path / "out", {"mapper_timeout_s": 0.2})
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- real video with empty frames

@pytest.mark.slow
def test_detect_on_a_real_video_with_empty_frames(shared_dir, tmp_path):
    import cv2

    from pme_sfm.detect import detect_people
    from pme_sfm.scene import load_scene

    src = cv2.VideoCapture(str(shared_dir / "data" / "pose2sim_single" / "videos" / "cam01.mp4"))
    w, h = int(src.get(cv2.CAP_PROP_FRAME_WIDTH)), int(src.get(cv2.CAP_PROP_FRAME_HEIGHT))
    scene = tmp_path / "scene"
    (scene / "videos").mkdir(parents=True)
    writer = cv2.VideoWriter(str(scene / "videos" / "cam01.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 60, (w, h))
    for _ in range(3):
        writer.write(np.full((h, w, 3), 128, np.uint8))  # nobody in view
    for _ in range(2):
        writer.write(src.read()[1])
    writer.release()
    (scene / "cameras.json").write_text(json.dumps({"cameras": {"cam01": {
        "model": "PINHOLE", "width": w, "height": h, "params": [1500, 1500, w / 2, h / 2]}}}))
    for reid in ("reid_onnx", "color_histogram"):
        detect_people.main(scene, {"models_dir": str(shared_dir / "models"), "reid": reid, "overwrite": True,
                                   "progress": False})
        frames = load_scene(scene).poses["cam01"]
        assert [len(frames[f]) for f in range(3)] == [0, 0, 0]
        assert len(frames[3]) >= 1 and frames[3].features is not None


def _stage_tables():
    from pme_sfm import pipeline, plugins, viewer
    from pme_sfm.scene import init_scene
    from pme_sfm.reconstruction import intrinsics
    from pme_sfm.sync import synchronize
    from pme_sfm.sync import timesync
    from pme_sfm.detect import detect_people
    from pme_sfm.export import merge_models
    from pme_sfm.reconstruction import scene_features
    from pme_sfm.datasets import panoptic, pizza, pose2sim, shelf
    from pme_sfm.matching import geometric, match_people

    tables = {"run": pipeline, "detect": detect_people, "match": match_people, "geometric": geometric,
              "reconstruct": reconstruct, "merge": merge_models, "scene_features": scene_features,
              "sync": synchronize, "sync estimate": timesync, "intrinsics": intrinsics, "init": init_scene,
              "view": viewer,
              **{f"convert {m.__name__}": m for m in (panoptic, pizza, pose2sim, shelf)}}
    out = {name: (m.default_conf, m.option_constraints) for name, m in tables.items()}
    for kind in plugins.KINDS:
        for name in plugins.available(kind):
            cls = plugins.get(kind, name)
            out[f"{kind} {name}"] = (cls.default_conf, cls.option_constraints)
    return out


@pytest.mark.parametrize("stage", sorted(_stage_tables()))
def test_every_option_of_every_stage_is_checked(stage):
    """Each key of a stage's default_conf has a declared constraint, which its default meets."""
    from pme_sfm.options import accepts

    defaults, constraints = _stage_tables()[stage]
    assert set(constraints) == set(defaults), f"{stage}: options without a constraint"
    for key, value in defaults.items():
        assert accepts(constraints[key], value), f"{stage}: default {key}={value!r} breaks its own constraint"
