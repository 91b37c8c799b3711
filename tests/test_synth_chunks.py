"""The synthesis frame chunk by frame chunk: the same scene as in one piece, and as the code before it.

The code before drew each camera's track noise as one [F x P x D] array (the AR(1) loop below, kept as the
reference), and a camera's feature jitter and sign flips straight from the appearance stream, all detections
at once. Chunked: the noise is made per window of frames, the draws are reserved and handed out per chunk.
"""
from __future__ import annotations

import numpy as np
import pytest

from pme_sfm.scene import load_scene, read_gt
from pme_sfm.synth import appearance, observe, people, synthesize
from pme_sfm.synth.draws import ReservedDraws
from pme_sfm.synth.synthesize import generate_scene, resolve_config, stream_scene


def _eager_track_noise(rng, num_frames, num_people, dim, rho):
    """The code before: the whole AR(1) noise of one camera at once."""
    noise = rng.standard_normal((num_frames, num_people, dim)) / np.sqrt(dim)
    tr = np.empty_like(noise)
    tr[0] = noise[0]
    for f in range(1, num_frames):
        tr[f] = rho * tr[f - 1] + np.sqrt(1 - rho ** 2) * noise[f]
    return tr


def test_reserved_draws_are_the_draws_in_one_piece_and_move_the_stream_as_far():
    direct = np.random.default_rng(5)
    normals, uniforms, after = direct.standard_normal((300, 7)), direct.random((300, 7)), direct.random(4)
    rng = np.random.default_rng(5)
    reserved_n = ReservedDraws(rng, "standard_normal", (7,), 300)
    reserved_u = ReservedDraws(rng, "random", (7,), 300)
    np.testing.assert_array_equal(rng.random(4), after)          # the stream moved past both blocks
    pieces = [reserved_u.take(1), reserved_u.take(120), reserved_u.take(179)]
    np.testing.assert_array_equal(np.concatenate(pieces), uniforms)
    np.testing.assert_array_equal(np.concatenate([reserved_n.take(299), reserved_n.take(1)]), normals)
    with pytest.raises(ValueError):
        reserved_n.take(1)
    reserved_n.restart()
    np.testing.assert_array_equal(reserved_n.take(300), normals)


def test_track_noise_window_by_window_is_the_whole_array():
    reference = _eager_track_noise(np.random.default_rng(2), 2500, 3, 16, 0.9)
    track = appearance.TrackNoise(np.random.default_rng(2), 2500, 3, 16, 0.9)
    frames = np.repeat(np.arange(2500), 3)
    persons = np.tile(np.arange(3), 2500)
    for lo, hi in [(0, 1), (1, 700), (900, 2100), (2100, 2500)]:   # increasing windows, with a gap
        sel = (frames >= lo) & (frames < hi)
        np.testing.assert_array_equal(track.at(frames[sel], persons[sel]), reference[frames[sel], persons[sel]])
    # an earlier frame again: made anew from frame 0, the same numbers
    np.testing.assert_array_equal(track.at(np.array([3, 1]), np.array([0, 2])), reference[[3, 1], [0, 2]])


@pytest.mark.parametrize("overrides", [
    {"num_frames": 23, "spurious_rate": 0.5, "similar_pairs": 1},
    {"num_frames": 17, "features": False},
    {"num_frames": 20, "camera_time_offsets_s": [0, 0.13, -0.2, 0.05, 0.3], "camera_fps": [25, 30, 25, 24, 25]},
])
def test_any_chunk_size_gives_the_same_scene(overrides):
    cfg = resolve_config("default", overrides)
    _, whole, gt_whole = generate_scene({**cfg, "num_frames": cfg["num_frames"]})
    for chunk in (1, 7):
        poses: dict = {}
        _, gt = stream_scene(cfg, lambda name, frames: poses.setdefault(name, {}).update(frames), chunk)
        assert poses.keys() == whole.keys()
        for cam in whole:
            assert sorted(poses[cam]) == sorted(whole[cam])
            for f, pf in whole[cam].items():
                np.testing.assert_array_equal(poses[cam][f].keypoints, pf.keypoints)
                if pf.features is None:
                    assert poses[cam][f].features is None
                else:
                    np.testing.assert_array_equal(poses[cam][f].features, pf.features)
                np.testing.assert_array_equal(gt.identities[(cam, f)], gt_whole.identities[(cam, f)])
        assert gt.info == gt_whole.info


def test_written_scene_is_the_generated_scene(tmp_path):
    cfg = resolve_config("default", {"num_frames": 9, "spurious_rate": 0.5})
    cameras, poses, gt_mem = generate_scene(cfg)
    root = synthesize.main(tmp_path / "s", overrides={"num_frames": 9, "spurious_rate": 0.5})
    scene, gt = load_scene(root), read_gt(root)
    for cam in cameras:
        for f, pf in poses[cam].items():
            np.testing.assert_allclose(scene.poses[cam][f].keypoints, pf.keypoints, atol=6e-4)
            np.testing.assert_allclose(scene.poses[cam][f].features, pf.features, atol=1e-5)
            np.testing.assert_array_equal(gt.identities[(cam, f)], gt_mem.identities[(cam, f)])


def _occlusion_every_pair(center_world, joints, caps_a, caps_b, radii, margin_m=0.12, chunk=32):
    """The code before: every person against every other, 32 frames at a time."""
    F, P = joints.shape[:2]
    occluded = np.zeros((F, P, 17), bool)
    occluder = np.full((F, P, 17), -1)
    ray = joints - center_world
    length = np.linalg.norm(ray, axis=-1, keepdims=True)
    end = center_world + ray * np.clip(1 - margin_m / np.maximum(length, 1e-9), 0, 1)
    not_self = ~np.eye(P, dtype=bool)[:, None, :, None]
    for f0 in range(0, F, chunk):
        sl = slice(f0, f0 + chunk)
        d = observe.segment_distance(center_world, end[sl][:, :, :, None, None],
                                     caps_a[sl][:, None, None], caps_b[sl][:, None, None])
        hit_q = ((d < radii[None, None, None]) & not_self[None]).any(-1)
        occluded[sl] = hit_q.any(-1)
        depth = np.linalg.norm(caps_a[sl].mean(-2) - center_world, axis=-1)
        score = np.where(hit_q, -depth[:, None, None, :], -np.inf)
        occluder[sl] = np.where(occluded[sl], np.argmax(score, -1), -1)
    return occluded, occluder


def test_occlusion_of_near_pairs_in_small_blocks_is_every_pairs():
    rng = np.random.default_rng(1)
    bodies = people.sample_bodies(9, (1.55, 1.95), rng)
    motion = people.simulate_motion(9, 12, 25.0, (3.0, 3.0), rng, bodies)
    joints = people.pose_joints(motion, bodies)
    capsules = people.body_capsules(joints, np.array([b.stature_m for b in bodies]))
    centre = np.array([4.0, -3.0, 2.0])
    whole = _occlusion_every_pair(centre, joints, *capsules)
    assert whole[0].any()
    for block in (1, 5000, 1 << 20):      # one pair at a time; three frames; every frame at once
        part = observe.occlusion(centre, joints, *capsules, max_block=block)
        np.testing.assert_array_equal(part[0], whole[0])
        np.testing.assert_array_equal(part[1], whole[1])
