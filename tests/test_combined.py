"""Background SIFT and joints in one COLMAP reconstruction, end to end on a small textured synthetic scene."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pme_sfm.errors import InputError

pycolmap = pytest.importorskip("pycolmap")
pytest.importorskip("open3d")

SIFT_OPTIONS = {"max_num_features": 3000}


@pytest.fixture(scope="module")
def textured(tmp_path_factory):
    """3 cameras 30 deg apart in the textured room, 60 frames, 640 x 360, reconstructed with GT identities."""
    from pme_sfm.reconstruction import reconstruct
    from pme_sfm.synth.synthesize import main as synthesize

    root = tmp_path_factory.mktemp("combined")
    scene = synthesize(root / "scene", preset="textured",
                       overrides={"num_cameras": 3, "num_frames": 60, "camera_yaw_span_deg": 60.0,
                                  "image_sizes": [[640, 360]], "features": False, "seed": 1})
    out = reconstruct.main(scene, scene / "gt" / "identities.jsonl", root / "out",
                           {"scene_feature_options": SIFT_OPTIONS})
    return scene, out


def _gt_alignment(scene, out):
    from pme_sfm.evaluation.ground_truth import read_cam_from_world
    from pme_sfm.evaluation.metrics import camera_errors
    from pme_sfm.scene import read_gt

    gt = read_gt(scene)
    est = read_cam_from_world(out)
    return gt, camera_errors(est, gt.cam_from_world)


@pytest.mark.slow
def test_synth_writes_background_images_and_planes(textured):
    scene, _ = textured
    import cv2

    info = json.loads((scene / "gt" / "info.json").read_text())
    assert {p["name"] for p in info["background"]["planes"]} >= {"floor", "wall_x-"}
    for name in ("cam0", "cam1", "cam2"):
        img = cv2.imread(str(scene / "images" / name / "000000.png"))
        assert img is not None and img.shape == (360, 640, 3) and img.std() > 20


@pytest.mark.slow
def test_both_kinds_of_points_in_one_model(textured):
    scene, out = textured
    report = json.loads((out / "report.json").read_text())
    assert report["cameras_registered"] == ["cam0", "cam1", "cam2"]
    sf = report["scene_features"]
    assert sf["enabled"] and sf["num_scene_points3D"] > 100 and sf["num_joint_points3D"] > 300
    assert (out / "scene_points.ply").stat().st_size > 0 and (out / "preview.png").stat().st_size > 0

    # no track mixes SIFT rows and joint rows
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    offsets = sf["joint_row_offset"]
    kinds = {frozenset(el.point2D_idx < offsets[rec.image(el.image_id).name] for el in p.track.elements)
             for p in rec.points3D.values()}
    assert kinds == {frozenset([True]), frozenset([False])}

    # the scene points lie on the rendered surfaces, the cameras are where they were rendered from
    from pme_sfm.export.pointcloud import model_scene_points
    from pme_sfm.synth.render import Plane, distance_to_planes

    gt, err = _gt_alignment(scene, out)
    assert err["rotation_deg_max"] < 0.5 and err["position_rel_max"] < 0.01
    planes = [Plane(**{k: tuple(v) if isinstance(v, list) else v for k, v in p.items()})
              for p in gt.info["background"]["planes"]]
    pts, _ = model_scene_points(rec, offsets)
    X = err["similarity"].apply(pts)
    d = distance_to_planes(X, planes)
    # walls are ~15 m away; 3 camera centres on an arc fix the alignment's rotation to ~0.2 deg only
    centres = np.array([-R.T @ t for R, t in gt.cam_from_world.values()])
    depth = np.linalg.norm(X[:, None] - centres[None], axis=2).min(axis=1)
    assert np.median(d / depth) < 0.01, np.median(d)


@pytest.mark.slow
def test_joint_rows_map_back_to_frame_person_joint(textured):
    """Database row offset + r is joint row r; keypoints_index.npz names every database row."""
    from pme_sfm.scene import load_scene, read_identities

    scene_dir, out = textured
    scene = load_scene(scene_dir)
    ids = read_identities(scene_dir / "gt" / "identities.jsonl")
    index = np.load(out / "keypoints_index.npz")
    report = json.loads((out / "report.json").read_text())
    offsets = report["scene_features"]["joint_row_offset"]
    with pycolmap.Database.open(str(out / "database.db")) as db:
        images = {img.name: img.image_id for img in db.read_all_images()}
        for cam, iid in images.items():
            kp = np.asarray(db.read_keypoints(iid))
            keys = index[f"keys_{cam}"]
            assert len(keys) == len(kp)
            n = offsets[cam]
            assert n > 100 and (keys[:n] == -1).all() and (keys[n:] >= 0).all()
            desc = db.read_descriptors(iid)
            # SIFT-typed descriptors for the SIFT rows only (UNDEFINED would abort COLMAP's matcher)
            assert desc.type == pycolmap.FeatureExtractorType.SIFT and desc.data.shape == (n, 128)
            # a database row's position is the pose file's joint of (frame, person, joint)
            for f, p, j in keys[n:][:: max(1, (len(keys) - n) // 50)]:
                pf = scene.poses[cam][int(f)]
                entry = int(np.flatnonzero(np.asarray(ids[(cam, int(f))]) == p)[0])
                row = n + int(np.flatnonzero((keys[n:] == [f, p, j]).all(1))[0])
                assert np.allclose(kp[row, :2], pf.keypoints[entry, j, :2] + 0.5, atol=1e-3)


@pytest.mark.slow
def test_joint_points_are_at_the_true_joints(textured):
    """Model points named by their rows' (frame, person, joint) sit at that GT joint."""
    scene, out = textured
    index = np.load(out / "keypoints_index.npz")
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    gt, err = _gt_alignment(scene, out)
    errors = []
    for p in rec.points3D.values():
        el = p.track.elements[0]
        f, pid, j = index[f"keys_{rec.image(el.image_id).name}"][el.point2D_idx]
        if f >= 0:
            errors.append(np.linalg.norm(err["similarity"].apply(p.xyz[None])[0] - gt.joints3d[f][pid][j]))
    assert len(errors) > 300 and np.median(errors) < 0.05


def test_scene_features_on_without_media_is_an_input_error(synth_scene, tmp_path):
    from pme_sfm.reconstruction import reconstruct

    scene = synth_scene("easy")
    with pytest.raises(InputError, match="no camera has videos"):
        reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out", {"scene_features": True})
    with pytest.raises(InputError, match="scene_features"):
        reconstruct.main(scene, scene / "gt" / "identities.jsonl", tmp_path / "out", {"scene_features": "yes"})
