"""`pme-sfm overlays`: the picture a user checks first, for scenes with and without media."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from pme_sfm.cli import main
from pme_sfm.errors import InputError
from pme_sfm.export.overlays import BLANK_BGR, draw_overlays
from pme_sfm.export.palette import identity_bgr
from pme_sfm.scene import load_scene, read_gt


def test_keypoint_only_scene_is_drawn_on_a_blank_canvas_per_identity(synth_scene, tmp_path):
    scene_dir = synth_scene("easy", num_frames=3)
    scene = load_scene(scene_dir)
    gt = read_gt(scene_dir)
    ids_path = scene_dir / "gt" / "identities.jsonl"
    assert main(["overlays", str(scene_dir), "--identities", str(ids_path), "-o", str(tmp_path / "ov"),
                 "--frame", "1"]) == 0
    cam = scene.camera_names[0]
    camera = scene.cameras[cam]
    image = cv2.imread(str(tmp_path / "ov" / f"{cam}_000001.jpg"))
    assert image.shape == (camera.height, camera.width, 3)
    # each GT person seen in that view appears in its colour; background stays the blank grey
    for pid in set(gt.identities[(cam, 1)]) - {-1}:
        color = np.array(identity_bgr(int(pid)))
        assert (np.abs(image.astype(int) - color).sum(-1) < 40).sum() > 50, pid
    assert np.median(image.reshape(-1, 3), axis=0).tolist() == pytest.approx(list(BLANK_BGR), abs=3)
    sheet = cv2.imread(str(tmp_path / "ov" / "all_views.jpg"))
    assert sheet is not None and sheet.shape[0] >= 360


def test_bad_identities_leave_no_overlays_folder(synth_scene, tmp_path):
    scene_dir = synth_scene("easy", num_frames=3)
    cam = load_scene(scene_dir).camera_names[0]
    with pytest.raises(InputError, match=cam):
        draw_overlays(scene_dir, {(cam, 0): np.array([0, 1, 2, 3, 4, 5, 6, 7, 8])}, tmp_path / "ov")
    assert not (tmp_path / "ov").exists() and not list(tmp_path.iterdir())
