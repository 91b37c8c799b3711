"""The final bundle adjustment over more frames than the mapper saw (reconstruction/final_adjustment.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pme_sfm.evaluation.ground_truth import read_cam_from_world
from pme_sfm.evaluation.metrics import rotation_error_deg
from pme_sfm.reconstruction import reconstruct
from pme_sfm.reconstruction.correspondences import Observations, adjustment_frames
from pme_sfm.scene import read_gt


def _observations(frames_per_camera: dict[str, list[int]]) -> Observations:
    obs = Observations()
    for cam, frames in frames_per_camera.items():
        obs.keys[cam] = np.array([[f, 0, 5] for f in frames], np.int64)
        obs.xy[cam] = np.zeros((len(frames), 2))
        obs.score[cam] = np.ones(len(frames))
    return obs


def test_adjustment_frames_are_spread_over_the_shared_frames_and_only_when_the_mapper_saw_fewer():
    obs = _observations({"a": list(range(100)), "b": list(range(0, 100, 2)), "c": [1]})
    shared = np.union1d(np.arange(0, 100, 2), [1])     # the frames in two or more cameras
    subset = shared[::10]
    assert adjustment_frames(obs, None, 40) is None    # the mapper saw every frame
    assert adjustment_frames(obs, subset, None) is None  # the option off
    assert adjustment_frames(obs, subset, len(subset)) is None  # no more frames than the mapper saw
    np.testing.assert_array_equal(adjustment_frames(obs, subset, 1000), shared)
    spread = adjustment_frames(obs, subset, 20)
    assert len(spread) == 20 and spread[0] == shared[0] and spread[-1] == shared[-1]
    assert set(spread) <= set(shared)


def _largest_relative_rotation_error(poses: dict, gt: dict) -> float:
    names = sorted(poses)
    return max(rotation_error_deg(poses[b][0] @ poses[a][0].T, gt[b][0] @ gt[a][0].T)
               for i, a in enumerate(names) for b in names[i + 1:])


@pytest.mark.slow
def test_final_adjustment_over_every_frame_after_a_mapper_on_a_few(synth_scene, tmp_path):
    """The mapper on 12 of 60 frames, then every frame adjusted: reported, the model's cameras are the final
    ones, and they are closer to the truth than the mapper's."""
    scene_dir = synth_scene("default", num_frames=60)
    ids = scene_dir / "gt" / "identities.jsonl"
    gt = read_gt(scene_dir).cam_from_world
    errors = {}
    for final in (None, 60):
        out = reconstruct.main(scene_dir, ids, tmp_path / f"out{final}",
                               {"max_mapping_frames": 12, "final_ba_frames": final})
        report = json.loads((out / "report.json").read_text())
        stats = report["model_cleanup"].get("final_bundle_adjustment")
        if final is None:
            assert stats is None and "final_bundle_adjustment_s" in report["timings_s"]
        else:
            assert stats["frames"] == 60 and stats["points3D"] > 1000 and "evenly spread" in stats["rule"]
        errors[final] = _largest_relative_rotation_error(read_cam_from_world(out), gt)
    assert errors[60] < errors[None]
