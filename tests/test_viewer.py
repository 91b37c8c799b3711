"""`pme-sfm view`: the Rerun recording of a run, read back with Rerun's own reader (rerun.chunk.RrdReader)."""
from __future__ import annotations

import json
import logging
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from pme_sfm.cli import main as cli_main
from pme_sfm.errors import InputError
from pme_sfm.export.palette import identity_rgb
from pme_sfm.scene import load_scene, read_identities, read_skeletons

rr = pytest.importorskip("rerun", reason="rerun-sdk is in the test extra: pip install -e '.[test]'")


def read_recording(path: Path) -> dict[str, list[dict]]:
    """{entity path: [row, ...]} of the first recording in an .rrd; a row maps column -> value
    (temporal columns as int64 nanoseconds)."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    out: dict[str, list[dict]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = {}
        for name in batch.schema.names:
            col = batch.column(name)
            if pa.types.is_temporal(col.type):
                col = col.cast(pa.int64())
            columns[name] = col.to_pylist()
        out.setdefault(chunk.entity_path, []).extend(
            {k: v[i] for k, v in columns.items()} for i in range(batch.num_rows))
    return out


def rgba(rgb) -> int:
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | 255


@pytest.fixture(scope="module")
def synthetic_run(synth_scene, tmp_path_factory):
    """A small synthetic scene (3 cameras, 2 people, 20 frames) and its `pme-sfm run` output."""
    from pme_sfm import pipeline

    scene = synth_scene("default", num_cameras=3, num_people=2, num_frames=20, seed=1)
    out = pipeline.main(scene, tmp_path_factory.mktemp("view") / "out", {"overlays": False})
    return scene, out


def _registered_poses(out: Path) -> dict[str, np.ndarray]:
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    return {rec.image(i).name: rec.image(i).cam_from_world().matrix() for i in rec.reg_image_ids()}


@pytest.mark.slow
def test_recording_holds_cameras_frames_people_and_views(synthetic_run, tmp_path):
    from pme_sfm import viewer

    scene_dir, out = synthetic_run
    path = viewer.main(out, scene_dir, {"output": str(tmp_path / "rec.rrd")})
    assert path == tmp_path / "rec.rrd" and [p.name for p in tmp_path.iterdir()] == ["rec.rrd"]
    rows = read_recording(path)
    skeletons = read_skeletons(out / "skeletons.jsonl")
    scene = load_scene(scene_dir)
    poses = _registered_poses(out)
    ids = sorted({p for people in skeletons.values() for p in people})
    assert len(poses) == 3 and len(ids) == 2

    expected = {"/", "/summary", "/world"}
    for cam in poses:
        expected |= {f"/world/cameras/{cam}{s}" for s in ("", "/border", "/detections", "/reprojection")}
    expected |= {f"/world/people/{p}" for p in ids}
    assert expected <= set(rows), sorted(set(rows))
    assert not {e for e in rows if e.startswith("/world/cameras/")} - expected   # no other camera entity

    # cameras: one pinhole each, with the model's cam_from_world
    pinholes = {e: r for e, rs in rows.items() for r in rs if r.get("Pinhole:image_from_camera")}
    assert sorted(pinholes) == sorted(f"/world/cameras/{c}" for c in poses)
    for cam, m in poses.items():
        transform = next(r for r in rows[f"/world/cameras/{cam}"] if r.get("Transform3D:translation"))
        np.testing.assert_allclose(transform["Transform3D:translation"][0], m[:, 3], atol=1e-5)
        mat = np.array(transform["Transform3D:mat3x3"][0]).reshape(3, 3, order="F")  # column-major in Rerun
        np.testing.assert_allclose(mat, m[:, :3], atol=1e-6)
        assert transform["Transform3D:relation"][0] == 2  # ChildFromParent: the transform is cam_from_world
        width, height = scene.cameras[cam].width, scene.cameras[cam].height
        np.testing.assert_allclose(pinholes[f"/world/cameras/{cam}"]["Pinhole:resolution"][0], [width, height])

    # frames: every frame of the scene and the skeletons, each 3D joint where skeletons.jsonl has it
    frames = {r["frame"] for e, rs in rows.items() if e.startswith("/world/people/") for r in rs}
    assert frames == set(skeletons) == set(range(20))
    assert not any("time" in r for rs in rows.values() for r in rs)   # no videos, no --fps: no seconds timeline
    det_frames = {r["frame"] for r in rows[f"/world/cameras/{scene.camera_names[0]}/detections"]}
    assert det_frames <= set(scene.frames) and len(det_frames) >= 15
    num_points = 0
    for pid in ids:
        for r in rows[f"/world/people/{pid}"]:
            joints = skeletons[r["frame"]][pid]
            ok = np.flatnonzero(np.isfinite(joints).all(axis=1))
            assert r["Points3D:keypoint_ids"] == ok.tolist()
            np.testing.assert_allclose(r["Points3D:positions"], joints[ok], atol=1e-5)
            assert r["Points3D:colors"] == [rgba(identity_rgb(pid))]
            num_points += len(ok)
    assert num_points == sum(np.isfinite(j).all(axis=1).sum() for p in skeletons.values() for j in p.values())

    # 2D detections coloured by matched identity (unmatched grey), in Rerun pixels (+0.5)
    identities = read_identities(out / "identities.jsonl")
    cam = scene.camera_names[1]
    row = next(r for r in rows[f"/world/cameras/{cam}/detections"] if r["frame"] == 7)
    pose = scene.poses[cam][7]
    pids = identities[(cam, 7)]
    want_xy, want_colour = [], []
    for kp, pid in zip(pose.keypoints, pids):
        ok = kp[:, 2] >= 0.2
        want_xy.append(kp[ok, :2] + 0.5)
        want_colour += [rgba(identity_rgb(int(pid)))] * int(ok.sum())
    np.testing.assert_allclose(row["Points2D:positions"], np.vstack(want_xy), atol=1e-4)
    assert row["Points2D:colors"] == want_colour
    # the reprojection of the 3D skeleton lands near the matched detections
    reproj = np.array(next(r for r in rows[f"/world/cameras/{cam}/reprojection"] if r["frame"] == 7)
                      ["Points2D:positions"])
    det = np.array(row["Points2D:positions"])
    nearest = np.linalg.norm(reproj[:, None] - det[None], axis=2).min(axis=1)
    assert np.median(nearest) < 10

    summary = rows["/summary"][0]["TextDocument:text"][0]
    report = json.loads((out / "report.json").read_text())
    assert "Cameras registered: 3/3" in summary and report["scale"]["method"] in summary


@pytest.mark.slow
def test_frame_range_without_scene_has_no_views(synthetic_run, tmp_path):
    from pme_sfm import viewer

    _, out = synthetic_run
    path = viewer.main(out, None, {"output": str(tmp_path / "part.rrd"), "frames": "5:10"})
    rows = read_recording(path)
    assert not any(e.endswith(("/detections", "/reprojection", "/image", "/border")) for e in rows)
    frames = {r["frame"] for e, rs in rows.items() if e.startswith("/world/people/") for r in rs}
    assert frames == set(range(5, 10))
    assert "No scene given" in rows["/summary"][0]["TextDocument:text"][0]


@pytest.mark.slow
def test_media_are_logged_as_downscaled_jpegs_on_a_seconds_timeline(synthetic_run, tmp_path):
    """A copy of the scene with one short video per camera: 20 JPEG frames per camera, longer side 480 px,
    the pinhole scaled alike, and a `time` timeline at the videos' 25 fps."""
    import cv2

    from pme_sfm import viewer

    scene_dir, out = synthetic_run
    scene_copy = tmp_path / "scene"
    shutil.copytree(scene_dir, scene_copy)
    scene = load_scene(scene_copy)
    (scene_copy / "videos").mkdir()
    for cam, camera in scene.cameras.items():
        writer = cv2.VideoWriter(str(scene_copy / "videos" / f"{cam}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25,
                                 (camera.width, camera.height))
        for f in range(20):
            frame = np.full((camera.height, camera.width, 3), 40, np.uint8)
            cv2.putText(frame, str(f), (50, 200), cv2.FONT_HERSHEY_SIMPLEX, 5, (255, 255, 255), 8)
            writer.write(frame)
        writer.release()
    path = viewer.main(out, scene_copy, {"output": str(tmp_path / "media.rrd")})
    rows = read_recording(path)
    for cam, camera in scene.cameras.items():
        images = rows[f"/world/cameras/{cam}/image"]
        assert sorted(r["frame"] for r in images) == list(range(20))
        assert all(r["EncodedImage:media_type"] == ["image/jpeg"] for r in images)
        image = cv2.imdecode(np.frombuffer(bytes(images[3]["EncodedImage:blob"][0]), np.uint8), cv2.IMREAD_COLOR)
        scale = 480 / max(camera.width, camera.height)
        assert max(image.shape[:2]) == 480
        pinhole = next(r for r in rows[f"/world/cameras/{cam}"] if r.get("Pinhole:resolution"))
        np.testing.assert_allclose(pinhole["Pinhole:resolution"][0], [camera.width * scale, camera.height * scale],
                                   rtol=1e-6)
        assert {r["time"] for r in images} == {round(f / 25 * 1e9) for f in range(20)}
        assert f"/world/cameras/{cam}/border" not in rows
    assert path.stat().st_size < 2e6


def _bad_out(tmp_path, synthetic_run):
    out = tmp_path / "no_model"
    out.mkdir()
    shutil.copy(synthetic_run[1] / "skeletons.jsonl", out)
    return [str(out)], "sparse", out


def _bad_scene(tmp_path, synthetic_run):
    scene_dir, out = synthetic_run
    other = tmp_path / "other_scene"
    shutil.copytree(scene_dir, other)
    cams = json.loads((other / "cameras.json").read_text())
    cams["cameras"] = {f"x{k}": v for k, v in cams["cameras"].items()}
    (other / "cameras.json").write_text(json.dumps(cams))
    for d in (other / "poses").iterdir():
        d.rename(d.with_name(f"x{d.name}"))
    return [str(out), "--scene", str(other), "--save", str(tmp_path / "r.rrd")], "cameras.json", tmp_path


def _bad_frames(tmp_path, synthetic_run):
    return ([str(synthetic_run[1]), "--frames", "1000:2000", "--save", str(tmp_path / "r.rrd")],
            "skeletons.jsonl", tmp_path)


def _copied_out(tmp_path, synthetic_run, name: str, content: str):
    out = tmp_path / "out_copy"
    shutil.copytree(synthetic_run[1], out, ignore=shutil.ignore_patterns("*.rrd"))
    (out / name).write_text(content)
    return [str(out), "--save", str(tmp_path / "r.rrd")], name, tmp_path


def _bad_index(tmp_path, synthetic_run):
    return _copied_out(tmp_path, synthetic_run, "keypoints_index.npz", "not an npz")


def _bad_report(tmp_path, synthetic_run):
    return _copied_out(tmp_path, synthetic_run, "report.json", "{cameras_registered")


def _short_skeleton(tmp_path, synthetic_run):
    row = {"frame": 0, "people": [{"id": 0, "joints": [[0.0, 0.0, 1.0]] * 16}]}
    return _copied_out(tmp_path, synthetic_run, "skeletons.jsonl", json.dumps(row) + "\n")


@pytest.mark.slow
@pytest.mark.parametrize("make", [_bad_out, _bad_scene, _bad_frames, _bad_index, _bad_report, _short_skeleton],
                         ids=["no_model", "other_scene", "frames", "index", "report", "skeleton"])
def test_bad_input_is_one_line_naming_the_file_and_writes_nothing(make, synthetic_run, tmp_path, caplog):
    args, named, folder = make(tmp_path, synthetic_run)
    before = sorted(p.name for p in folder.iterdir())
    with caplog.at_level(logging.ERROR):
        assert cli_main(["view", *args]) == 2
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0] and named in errors[0], errors
    assert sorted(p.name for p in folder.iterdir()) == before   # no .rrd, no temporary file
    assert not list(synthetic_run[1].glob(".tmp-*"))


@pytest.mark.parametrize("bad", ["5", "a:b", "9:3"])
def test_frames_option_is_checked(bad):
    from pme_sfm.viewer import parse_frames

    with pytest.raises(InputError, match="--frames"):
        parse_frames(bad)
    assert parse_frames("3:") == [3, None] and parse_frames(":7") == [None, 7]


def test_without_rerun_view_says_how_to_install_it(tmp_path, monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "rerun", None)   # `import rerun` now raises ImportError
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "cameras.json").write_text("{}")   # `run` checks for rerun before reading the scene
    with caplog.at_level(logging.ERROR):
        assert cli_main(["view", str(tmp_path)]) == 1
        assert cli_main(["run", str(tmp_path / "scene"), "-o", str(tmp_path / "out"), "--view"]) == 1
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 2 and all("pip install" in e and ".[viewer]" in e and "\n" not in e for e in errors)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_run_view_flag_and_spawn_without_display(synthetic_run, monkeypatch, caplog):
    scene_dir, out = synthetic_run
    (out / "recording.rrd").unlink(missing_ok=True)
    assert cli_main(["run", str(scene_dir), "-o", str(out), "--view"]) == 0   # stages skipped, recording written
    assert (out / "recording.rrd").is_file()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    with caplog.at_level(logging.WARNING):
        assert cli_main(["view", str(out), "--spawn", "--frames", "0:3"]) == 0
    assert any("no display" in r.getMessage() and "rerun " in r.getMessage() for r in caplog.records)
    assert {r["frame"] for e, rs in read_recording(out / "recording.rrd").items()
            if e.startswith("/world/people/") for r in rs} == {0, 1, 2}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_serve_prints_the_address_of_the_web_viewer(synthetic_run, tmp_path):
    _, out = synthetic_run
    web, grpc = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "pme_sfm", "-q", "view", str(out), "--save",
                             str(tmp_path / "s.rrd"), "--serve", "--port", str(web), "--grpc-port", str(grpc)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith(f"web viewer: http://localhost:{web}/?url="), (line, proc.stderr.read())
        assert f"127.0.0.1%3A{grpc}" in line
        deadline = time.time() + 30
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5) as page:
                    assert page.status == 200 and b"<html" in page.read().lower()
                break
            except OSError:
                if time.time() > deadline:
                    raise
                time.sleep(0.5)
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert (tmp_path / "s.rrd").is_file()


@pytest.mark.slow
def test_floor_world_frame_gets_z_up_and_a_floor_grid(synthetic_run, tmp_path):
    from pme_sfm import pipeline, viewer

    scene_dir, out = synthetic_run
    camera_frame = read_recording(viewer.main(out, None, {"output": str(tmp_path / "cam.rrd")}))
    assert "/world/floor" not in camera_frame
    assert camera_frame["/world"][0]["ViewCoordinates:xyz"] == [[3, 2, 5]]   # RDF: the origin camera's axes
    floor_out = pipeline.main(scene_dir, tmp_path / "floor", {"overlays": False, "view": True,
                                                              "reconstruct": {"world_frame": "floor"}})
    rows = read_recording(floor_out / "recording.rrd")
    assert rows["/world"][0]["ViewCoordinates:xyz"] == [[3, 5, 1]]          # right, forward, up: z up
    lines = np.array(rows["/world/floor"][0]["LineStrips3D:strips"])
    assert lines.shape[1:] == (2, 3) and len(lines) > 4 and np.all(lines[..., 2] == 0)


@pytest.mark.parametrize("config, named", [({"jpeg_quality": 0}, "jpeg_quality"), ({"frames": [1]}, "frames"),
                                           ({"media_every": 0}, "media_every"), ({"output": "x.json"}, "x.json"),
                                           ({"colour": "red"}, "colour")])
def test_bad_options_are_refused_before_any_work(config, named, tmp_path):
    from pme_sfm import viewer

    with pytest.raises(InputError, match=named):
        viewer.main(tmp_path / "missing", None, config)


@pytest.mark.slow
def test_a_killed_view_leaves_a_temporary_that_the_next_one_removes(synthetic_run, tmp_path):
    from pme_sfm import viewer

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / f".tmp-rec.rrd-{dead}-rrd"
    stale.write_bytes(b"half a recording")
    viewer.main(synthetic_run[1], None, {"output": str(tmp_path / "rec.rrd"), "frames": "0:2"})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.rrd"]
