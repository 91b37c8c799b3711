"""2D joints along tracklets (pme_sfm.reconstruction.joints2d): left/right flips and smoothing."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_path

from pme_sfm import skeleton
from pme_sfm.reconstruction.joints2d import (FLIP_GROUPS, clean_tracklet_joints, fix_tracklet_flips,
                                             smooth_tracklet, tracklets)
from pme_sfm.reconstruction.left_right import mirror_joints
from pme_sfm.scene import Camera, PoseFrame, Scene

J = skeleton.JOINT_INDEX


def walking_tracklet(num_frames: int = 9, step_px: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """A frontal person walking right at a steady speed: left joints 30 px right of the right ones."""
    base = np.zeros((skeleton.NUM_JOINTS, 3))
    for name, i in J.items():
        side = 15.0 if name.startswith("l_") else -15.0 if name.startswith("r_") else 0.0
        height = {"eye": 10, "ear": 12, "shoulder": 40, "elbow": 80, "wrist": 120, "hip": 130, "knee": 190,
                  "ankle": 250}.get(name[2:], 0)
        base[i] = (200 + side, 100 + height, 0.9)
    frames = np.arange(10, 10 + num_frames)
    K = np.repeat(base[None], num_frames, axis=0)
    K[:, :, 0] += step_px * (frames - frames[0])[:, None]
    return frames, K


def swap_group(K: np.ndarray, t: int, group) -> None:
    g = np.asarray(group)
    m = mirror_joints()[g]
    K[t, np.concatenate([g, m])] = K[t, np.concatenate([m, g])]


def test_a_flipped_arm_pair_in_one_frame_is_relabelled_and_nothing_else_moves():
    frames, truth = walking_tracklet()
    K = truth.copy()
    swap_group(K, 4, FLIP_GROUPS[0])  # arms flipped in frame 14
    fixed, swaps = fix_tracklet_flips(frames, K)
    assert swaps == 1
    np.testing.assert_array_equal(fixed, truth)
    assert not np.array_equal(K, truth)  # the input is not changed in place


def test_flips_in_two_groups_of_two_frames_apart_are_both_found():
    frames, truth = walking_tracklet(12)
    K = truth.copy()
    swap_group(K, 3, FLIP_GROUPS[1])
    swap_group(K, 8, FLIP_GROUPS[0])
    fixed, swaps = fix_tracklet_flips(frames, K)
    assert swaps == 2
    np.testing.assert_array_equal(fixed, truth)


def test_a_side_on_person_whose_left_and_right_overlap_is_not_relabelled():
    frames, K = walking_tracklet()
    rng = np.random.default_rng(0)
    mirror = mirror_joints()
    for i in range(skeleton.NUM_JOINTS):  # left and right 1 px apart, 1 px noise: no side is clear
        if mirror[i] != i:
            K[:, i, 0] = K[:, mirror[i], 0] if skeleton.COCO17_JOINTS[i].startswith("r_") else K[:, i, 0]
    K[..., :2] += rng.normal(0, 1.0, K[..., :2].shape)
    fixed, swaps = fix_tracklet_flips(frames, K)
    assert swaps == 0
    np.testing.assert_array_equal(fixed, K)


def test_a_flip_needs_neighbours_within_the_window():
    frames, K = walking_tracklet(3)
    frames = np.array([0, 10, 20])  # no neighbour within 2 frames
    swap_group(K, 1, FLIP_GROUPS[0])
    assert fix_tracklet_flips(frames, K)[1] == 0


def test_low_score_joints_give_no_evidence_for_a_flip():
    frames, K = walking_tracklet()
    swap_group(K, 4, FLIP_GROUPS[0])
    K[4, [J["l_shoulder"], J["l_elbow"], J["l_wrist"]], 2] = 0.1  # only one pair left above min_score
    assert fix_tracklet_flips(frames, K, min_score=0.3)[1] == 0


def test_smoothing_keeps_steady_motion_and_removes_a_one_frame_jump():
    frames, truth = walking_tracklet(11)
    K = truth.copy()
    K[5, J["l_wrist"], :2] += (40.0, -25.0)
    smooth, moved = smooth_tracklet(frames, K, 5)
    # a median next to a jump picks a neighbouring frame's value: off by at most one frame's step (4 px)
    assert np.abs(smooth - truth).max() <= 4.0
    np.testing.assert_array_equal(np.delete(smooth, J["l_wrist"], axis=1), np.delete(truth, J["l_wrist"], axis=1))
    assert 1 <= moved <= 3
    assert smooth_tracklet(frames, K, 1) == (pytest.approx(K), 0)  # window 1 = off


def test_smoothing_leaves_low_score_joints_and_scores_alone():
    frames, K = walking_tracklet(7)
    K[3, J["r_knee"], :2] += 30.0
    K[3, J["r_knee"], 2] = 0.2
    smooth, _ = smooth_tracklet(frames, K, 5, min_score=0.3)
    np.testing.assert_array_equal(smooth[3, J["r_knee"]], K[3, J["r_knee"]])
    np.testing.assert_array_equal(smooth[..., 2], K[..., 2])


def small_scene(K: np.ndarray, frames: np.ndarray) -> Scene:
    """One camera; each frame holds the tracklet's person (row 1) and a bystander (row 0)."""
    cam = Camera("c0", "PINHOLE", 640, 480, [500.0, 500.0, 320.0, 240.0])
    bystander = K[0].copy()
    poses = {"c0": {int(f): PoseFrame(np.stack([bystander, k])) for f, k in zip(frames, K)}}
    return Scene(root=None, cameras={"c0": cam}, poses=poses)


def test_clean_tracklet_joints_changes_only_matched_tracklets_and_not_the_input():
    frames, truth = walking_tracklet()
    K = truth.copy()
    swap_group(K, 4, FLIP_GROUPS[1])
    scene = small_scene(K, frames)
    before = {f: pf.keypoints.copy() for f, pf in scene.poses["c0"].items()}
    ids = {("c0", int(f)): np.array([-1, 7]) for f in frames}
    assert list(tracklets(scene, ids)) == [("c0", 7)]
    cleaned, stats = clean_tracklet_joints(scene, ids, fix_flips=True, smooth_frames=0)
    assert stats == {"left_right_flips_2d": 1, "joints_smoothed_2d": 0}
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(cleaned.poses["c0"][f].keypoints[1], truth[i])
        np.testing.assert_array_equal(cleaned.poses["c0"][f].keypoints[0], before[f][0])  # unmatched
        np.testing.assert_array_equal(scene.poses["c0"][f].keypoints, before[f])
    assert clean_tracklet_joints(scene, ids, False, 0)[0] is scene  # both off: nothing copied


# ----------------------------------------------------------------------------- real detections

@pytest.fixture(scope="module")
def shelf_scene(tmp_path_factory):
    from pme_sfm.datasets import convert

    return convert.main("shelf", shared_path("data", "shelf"), tmp_path_factory.mktemp("shelf") / "scene")


def shelf_errors_to_gt_px(scene, gt) -> np.ndarray:
    """Pixel distance of every matched COCO-17 joint (score >= 0.3) to the projected GT joint."""
    from pme_sfm.datasets import project_world
    from pme_sfm.datasets.shelf import common_joints

    i_gt, i_det = common_joints("SHELF15", "COCO17")
    errors = []
    for (cam, pid), rows in tracklets(scene, gt.identities).items():
        R, t = gt.cam_from_world[cam]
        for f, r in rows:
            if pid in gt.joints3d.get(f, {}):
                px, _ = project_world(scene.cameras[cam], R, t, gt.joints3d[f][pid])
                k = scene.poses[cam][f].keypoints[r]
                ok = k[i_det, 2] >= 0.3
                errors.extend(np.linalg.norm(k[i_det][ok, :2] - px[i_gt][ok], axis=1))
    return np.array(errors)


def test_smoothing_shelf_openpose_tracklets_brings_joints_closer_to_the_gt(shelf_scene):
    """Real OpenPose joints along the GT identities of Shelf: a 5-frame median moves them towards the
    GT projections (mean 15.9 -> 15.7 px, beyond 50 px 2.07% -> 1.90% when measured), and the
    flip check finds almost nothing to relabel on these detections (2 groups in 25,640 joints)."""
    from pme_sfm.scene import load_scene, read_gt

    scene, gt = load_scene(shelf_scene), read_gt(shelf_scene)
    before = shelf_errors_to_gt_px(scene, gt)
    smoothed, stats = clean_tracklet_joints(scene, gt.identities, fix_flips=False, smooth_frames=5)
    after = shelf_errors_to_gt_px(smoothed, gt)
    assert len(after) == len(before) > 20000
    assert stats["joints_smoothed_2d"] > len(before) // 2
    assert after.mean() < before.mean() - 0.1
    assert (after > 50).mean() < (before > 50).mean()
    flipped, stats = clean_tracklet_joints(scene, gt.identities, fix_flips=True, smooth_frames=0)
    assert stats["left_right_flips_2d"] < 20
    assert shelf_errors_to_gt_px(flipped, gt).mean() <= before.mean() + 0.01


@pytest.mark.parametrize("key,value", [("smooth_2d_frames", -1), ("smooth_2d_frames", 2.5), ("fix_2d_flips", "yes")])
def test_the_reconstruct_options_of_the_2d_signals_refuse_bad_values(key, value):
    from pme_sfm.errors import InputError
    from pme_sfm.reconstruction.reconstruct import merge_conf

    assert merge_conf({"smooth_2d_frames": 5, "fix_2d_flips": True})["smooth_2d_frames"] == 5
    with pytest.raises(InputError, match=key):
        merge_conf({key: value})
