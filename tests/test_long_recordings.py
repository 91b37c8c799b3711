"""Long recordings: the lean paths of `reconstruct` (stacked readers, the DLT of every frame, the
re-triangulation of changed keys, the clean-up per person and joint) give value for value what the
per-frame code they replaced gave. The replaced code is kept here, verbatim in behaviour, as the
reference. Speed is the benchmark's (tools/bench_scale.py), not the tests'."""
from __future__ import annotations

import json

import numpy as np
import pytest

from pme_sfm import geometry, skeleton
from pme_sfm.errors import InputError
from pme_sfm.scene import detections
from pme_sfm.reconstruction import correspondences, reconstruct, scale, skeletons, triangulation
from pme_sfm.reconstruction.correspondences import Observations
from pme_sfm.scene import load_scene, read_gt, read_identities, read_skeletons

NUM_FRAMES = 60


@pytest.fixture(scope="module")
def scene_dir(synth_scene):
    return synth_scene("default", num_frames=NUM_FRAMES)


@pytest.fixture(scope="module")
def scene(scene_dir):
    return load_scene(scene_dir)


@pytest.fixture(scope="module")
def identities(scene_dir):
    return read_identities(scene_dir / "gt" / "identities.jsonl")


@pytest.fixture(scope="module")
def gt_poses(scene_dir):
    return read_gt(scene_dir).cam_from_world


def _assert_same_observations(a: Observations, b: Observations) -> None:
    assert a.cameras == b.cameras and a.duplicate_ids == b.duplicate_ids
    for cam in a.cameras:
        for x, y in ((a.keys, b.keys), (a.xy, b.xy), (a.score, b.score)):
            assert x[cam].dtype == y[cam].dtype
            np.testing.assert_array_equal(x[cam], y[cam])


# ----------------------------------------------------------------------------- reading

def test_pose_files_read_at_once_equal_person_by_person(scene_dir, scene, monkeypatch):
    """The stacked reading of a usual pose file gives the arrays of the person-by-person reading."""
    monkeypatch.setattr(detections, "_regular_people", lambda people: None)  # the person-by-person path
    slow = load_scene(scene_dir)
    assert scene.poses.keys() == slow.poses.keys()
    for cam, frames in scene.poses.items():
        assert frames.keys() == slow.poses[cam].keys()
        for f, pf in frames.items():
            np.testing.assert_array_equal(pf.keypoints, slow.poses[cam][f].keypoints)
            np.testing.assert_array_equal(pf.features, slow.poses[cam][f].features)


@pytest.mark.parametrize("bad", [True, "1.5", None, float("nan"), 10**400, [1.0]])
def test_a_value_that_is_not_a_finite_number_is_refused_by_both_readings(tmp_path, bad):
    person = {"pose_keypoints_2d": [10.0, 20.0, 0.9] * 17, "feature": [0.5] * 8}
    for field in ("pose_keypoints_2d", "feature"):
        p = json.loads(json.dumps(person))
        p[field][4] = bad
        path = tmp_path / f"{field}_000001.json"
        path.write_text(json.dumps({"people": [person, p]}))  # NaN is written as Python's json does
        with pytest.raises(InputError, match="finite numbers"):
            detections.read_openpose_json(path)


def test_features_can_be_left_out_but_are_still_checked(scene_dir, scene):
    lean = load_scene(scene_dir, features=False)
    assert scene.has_features and not lean.has_features
    for cam, frames in scene.poses.items():
        for f, pf in frames.items():
            np.testing.assert_array_equal(pf.keypoints, lean.poses[cam][f].keypoints)


def _build_observations_per_entry(scene, identities, joints=tuple(range(17)), min_score=0.3) -> Observations:
    """The per-entry loop ``build_observations`` replaced."""
    thresholds = correspondences.min_score_per_joint(min_score)
    joints = np.asarray(sorted(set(int(j) for j in joints)), dtype=int)
    obs = Observations()
    for cam in scene.camera_names:
        rows_k, rows_xy, rows_s, dup = [], [], [], 0
        for frame, pf in sorted(scene.poses.get(cam, {}).items()):
            ids = identities.get((cam, frame))
            if ids is None or len(pf) == 0 or len(ids) != len(pf):
                continue
            ids = np.asarray(ids, dtype=int)
            valid = ids >= 0
            uniq, counts = np.unique(ids[valid], return_counts=True)
            repeated = uniq[counts > 1]
            if len(repeated):
                dup += int(np.isin(ids, repeated).sum())
                valid &= ~np.isin(ids, repeated)
            for p in np.flatnonzero(valid):
                kp = pf.keypoints[p]
                ok = (kp[joints, 2] >= thresholds[joints]) & (kp[joints, 2] > 0)
                ok &= np.isfinite(kp[joints, :2]).all(axis=1)
                js = joints[ok]
                if len(js):
                    rows_k.append(np.stack([np.full(len(js), frame), np.full(len(js), ids[p]), js], 1))
                    rows_xy.append(kp[js, :2])
                    rows_s.append(kp[js, 2])
        keys = np.concatenate(rows_k).astype(np.int64) if rows_k else np.zeros((0, 3), np.int64)
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
        obs.keys[cam] = keys[order]
        obs.xy[cam] = np.concatenate(rows_xy)[order].astype(float) if rows_k else np.zeros((0, 2))
        obs.score[cam] = np.concatenate(rows_s)[order].astype(float) if rows_k else np.zeros(0)
        if dup:
            obs.duplicate_ids[cam] = dup
    return obs


@pytest.mark.parametrize("joints, min_score", [(range(17), 0.3), (skeleton.BODY_JOINTS, [0.1] * 17)])
def test_observations_stacked_per_camera_equal_the_per_entry_loop(scene, identities, joints, min_score):
    ids = dict(identities)
    cam = scene.camera_names[1]
    frames = sorted(f for c, f in ids if c == cam)
    twice = next(f for f in frames if (ids[(cam, f)] >= 0).sum() >= 2)
    ids[(cam, twice)] = ids[(cam, twice)].copy()
    ids[(cam, twice)][ids[(cam, twice)] >= 0] = ids[(cam, twice)].max()  # one id twice in a view
    ids[(cam, frames[-1])] = np.append(ids[(cam, frames[-1])], 7)         # a wrong id count: skipped
    del ids[(scene.camera_names[2], frames[3])]                           # no ids for a frame
    new = correspondences.build_observations(scene, ids, joints, min_score)
    assert new.duplicate_ids[cam] >= 2
    _assert_same_observations(new, _build_observations_per_entry(scene, ids, joints, min_score))


# ----------------------------------------------------------------------------- triangulation

def test_null_vectors_equal_the_svd_on_a_scenes_triangulations(scene, identities, gt_poses):
    """The DLT's null vectors (adjugate inverse iteration) against numpy's SVD on the matrices of a
    scene's two-view hypotheses and refinements, and on degenerate ones (the SVD fallback)."""
    obs = correspondences.build_observations(scene, identities, min_score=0.1)
    names = list(gt_poses)
    allk, uv, valid = triangulation.gather_views(obs, scene.cameras, names)
    P = np.stack([np.c_[gt_poses[c][0], gt_poses[c][1]] for c in names])
    both = valid[:, 0] & valid[:, 1]
    matrices = []
    for cams, w in ((P[:2], np.ones((both.sum(), 2))), (P, valid[both].astype(float))):
        sel = uv[both][:, :len(cams)]
        rows_u = (sel[..., 0:1] * cams[None, :, 2] - cams[None, :, 0]) * w[..., None]
        rows_v = (sel[..., 1:2] * cams[None, :, 2] - cams[None, :, 1]) * w[..., None]
        matrices.append(np.concatenate([rows_u, rows_v], axis=1))
    rng = np.random.default_rng(0)
    degenerate = np.zeros((3, 4, 4))
    degenerate[1, 0] = rng.normal(size=4)            # rank 1: a plane of null vectors
    degenerate[2] = np.eye(4)                        # all singular values equal
    for A in matrices + [degenerate]:
        x = geometry.smallest_right_singular_vectors(A)
        ref = np.linalg.svd(A)[2][:, -1]
        np.testing.assert_allclose(np.linalg.norm(x, axis=1), 1.0, rtol=1e-12)
        residual, best = np.linalg.norm(np.einsum("nij,nj->ni", A, x), axis=1), np.linalg.svd(A)[1][:, -1]
        np.testing.assert_allclose(residual, best, rtol=1e-9, atol=1e-15)
        if A is not degenerate:
            X, Xr = x[:, :3] / x[:, 3:], ref[:, :3] / ref[:, 3:]
            assert (np.abs(X - Xr).max(1) <= 1e-10 * np.abs(Xr).max(1)).all()


def _swap_wrists(obs: Observations, cam: str, every: int) -> Observations:
    """A copy of ``obs`` whose left and right wrists are exchanged in every ``every``-th frame of ``cam``."""
    out = Observations({c: k.copy() for c, k in obs.keys.items()}, dict(obs.xy), dict(obs.score))
    keys = out.keys[cam]
    lw, rw = skeleton.JOINT_INDEX["l_wrist"], skeleton.JOINT_INDEX["r_wrist"]
    hit = (keys[:, 0] % every == 0) & np.isin(keys[:, 2], [lw, rw])
    keys[hit, 2] = np.where(keys[hit, 2] == lw, rw, lw)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    out.keys[cam], out.xy[cam], out.score[cam] = keys[order], obs.xy[cam][order], obs.score[cam][order]
    return out


def test_only_changed_keys_are_triangulated_again_with_the_same_result(scene, identities, gt_poses):
    obs = _swap_wrists(correspondences.build_observations(scene, identities, min_score=0.1), "cam2", every=3)
    allk, X, _, _ = triangulation.triangulate_keys(obs, scene.cameras, gt_poses, 12.0, 2.0)
    ok = np.isfinite(X).all(1)
    fixed, swaps = skeletons.fix_left_right_swaps(obs, scene.cameras, gt_poses, (allk[ok], X[ok]), 12.0)
    assert swaps["cam2"] > 0
    changed = triangulation.changed_keys(obs, fixed)
    assert 0 < len(changed) < 0.2 * len(allk)
    lean_k, lean_X = triangulation.retriangulate_changed(obs, fixed, allk, X, scene.cameras, gt_poses, 12.0, 2.0)
    full_k, full_X, _, _ = triangulation.triangulate_keys(fixed, scene.cameras, gt_poses, 12.0, 2.0)
    np.testing.assert_array_equal(lean_k, full_k)
    np.testing.assert_array_equal(lean_X, full_X)


def test_left_right_repair_from_arrays_equals_from_a_dict(scene, identities, gt_poses):
    obs = _swap_wrists(correspondences.build_observations(scene, identities, min_score=0.1), "cam1", every=4)
    allk, X, _, _ = triangulation.triangulate_keys(obs, scene.cameras, gt_poses, 12.0, 2.0)
    ok = np.isfinite(X).all(1)
    a, swaps_a = skeletons.fix_left_right_swaps(obs, scene.cameras, gt_poses, (allk[ok], X[ok]), 12.0)
    b, swaps_b = skeletons.fix_left_right_swaps(obs, scene.cameras, gt_poses, dict(zip(allk[ok], X[ok])), 12.0)
    assert swaps_a == swaps_b and swaps_a["cam1"] > 0
    _assert_same_observations(a, b)


# ----------------------------------------------------------------------------- clean-up over the sequence

def _person_tracks_per_pid(skel):
    out = {}
    for pid in sorted({p for people in skel.values() for p in people}):
        frames = np.array(sorted(f for f, people in skel.items() if pid in people), dtype=int)
        out[pid] = frames, np.stack([np.asarray(skel[f][pid], float) for f in frames])
    return out


def _running_median_per_frame(frames, X, half):
    out = X.copy()
    for i, f in enumerate(frames):
        before = i - np.searchsorted(frames, f - half)
        after = np.searchsorted(frames, f + half, side="right") - 1 - i
        h = min(before, after)
        if h > 0:
            out[i] = np.median(X[i - h:i + h + 1], axis=0)
    return out


def _median_filter_per_frame(skel, window_frames):
    half, changed = int(window_frames) // 2, 0
    for pid, (frames, J) in _person_tracks_per_pid(skel).items():
        out = J.copy()
        for j in range(J.shape[1]):
            ok = np.isfinite(J[:, j]).all(1)
            if ok.sum() >= 3:
                out[ok, j] = _running_median_per_frame(frames[ok], J[ok, j], half)
        changed += int((np.abs(out - J) > 0).any(-1).sum())
        for i, f in enumerate(frames):
            skel[int(f)][pid] = out[i]
    return changed


def _interpolate_gaps_per_gap(skel, max_gap_frames):
    filled = 0
    for pid, (frames, J) in _person_tracks_per_pid(skel).items():
        for j in range(J.shape[1]):
            known = np.flatnonzero(np.isfinite(J[:, j]).all(1))
            for a, b in zip(known[:-1], known[1:]):
                if b - a <= 1 or frames[b] - frames[a] - 1 > max_gap_frames:
                    continue
                w = (frames[a + 1:b] - frames[a]) / (frames[b] - frames[a])
                J[a + 1:b, j] = (1 - w)[:, None] * J[a, j] + w[:, None] * J[b, j]
                filled += int(b - a - 1)
        for i, f in enumerate(frames):
            skel[f][pid] = J[i]
    return filled


def _copy(skel):
    return {f: {p: j.copy() for p, j in people.items()} for f, people in skel.items()}


def _assert_same_skeletons(a, b):
    assert list(a) == list(b)
    for f in a:
        assert list(a[f]) == list(b[f])
        for p in a[f]:
            np.testing.assert_array_equal(a[f][p], b[f][p])


@pytest.fixture(scope="module")
def raw_skeletons(scene, identities, gt_poses):
    """The scene's people triangulated from the GT cameras, with gaps: frames missing, joints dropped."""
    obs = correspondences.build_observations(scene, identities, min_score=0.1)
    skel, _ = skeletons.triangulate_skeletons(obs, scene.cameras, gt_poses, 12.0, 2.0)
    rng = np.random.default_rng(1)
    for f in list(skel)[5::9]:
        skel.pop(f)
    for people in skel.values():
        for joints in people.values():
            joints[rng.random(17) < 0.1] = np.nan
            joints += rng.normal(0, 0.01, joints.shape)
    return skel


@pytest.mark.parametrize("window", [3, 5, 9])
def test_running_median_per_joint_equals_the_per_frame_loop(raw_skeletons, window):
    a, b = _copy(raw_skeletons), _copy(raw_skeletons)
    assert skeletons.median_filter(a, window) == _median_filter_per_frame(b, window) > 0
    _assert_same_skeletons(a, b)


@pytest.mark.parametrize("max_gap", [1, 3, 10])
def test_gap_filling_per_joint_equals_the_per_gap_loop(raw_skeletons, max_gap):
    a, b = _copy(raw_skeletons), _copy(raw_skeletons)
    assert skeletons.interpolate_gaps(a, max_gap) == _interpolate_gaps_per_gap(b, max_gap) > 0
    _assert_same_skeletons(a, b)


def test_person_tracks_and_statures_equal_the_per_frame_loops(raw_skeletons):
    tracks, ref = skeletons.person_tracks(raw_skeletons), _person_tracks_per_pid(raw_skeletons)
    assert list(tracks) == list(ref)
    for pid in ref:
        np.testing.assert_array_equal(tracks[pid][0], ref[pid][0])
        np.testing.assert_array_equal(tracks[pid][1], ref[pid][1])
    lengths: dict = {}
    for people in raw_skeletons.values():
        for pid, joints in people.items():
            for b, (pairs, _) in enumerate(scale.LEG_BONES_STATURE_FRACTION):
                for a, c in pairs:
                    d = float(np.linalg.norm(joints[a] - joints[c]))
                    if np.isfinite(d):
                        lengths.setdefault(pid, {}).setdefault(b, []).append(d)
    expected = {pid: float(np.mean([np.median(v) / scale.LEG_BONES_STATURE_FRACTION[b][1]
                                    for b, v in per.items()])) for pid, per in lengths.items()}
    assert scale.person_statures(raw_skeletons, min_measures=1) == expected


def test_skeletons_from_points_put_every_joint_in_its_frame_and_person():
    keys = np.array([[0, 2, 5], [0, 2, 16], [0, 9, 0], [3, 2, 1]])
    X = np.arange(12.0).reshape(4, 3)
    out = skeletons.skeletons_from_points(correspondences.pack_keys(keys), X)
    assert list(out) == [0, 3] and list(out[0]) == [2, 9] and list(out[3]) == [2]
    np.testing.assert_array_equal(out[0][2][[5, 16]], X[:2])
    assert np.isnan(np.delete(out[0][2], [5, 16], axis=0)).all()
    np.testing.assert_array_equal(out[3][2][1], X[3])
    assert skeletons.skeletons_from_points(np.zeros(0, np.int64), np.zeros((0, 3))) == {}


# ----------------------------------------------------------------------------- the stage

@pytest.mark.slow
def test_a_subset_mapping_still_writes_every_frame_to_skeletons_trc_and_ply(scene_dir, tmp_path):
    """The mapper on 20 of 60 frames: the report says which, skeletons.jsonl has every frame with
    people, each TRC file every frame from the person's first to last, joints.ply every joint."""
    import trimesh

    out = reconstruct.main(scene_dir, scene_dir / "gt" / "identities.jsonl", tmp_path / "out",
                           {"max_mapping_frames": 20})
    report = json.loads((out / "report.json").read_text())
    assert len(report["mapping_frames"]["frames"]) == 20 and "evenly spread" in report["mapping_frames"]["rule"]
    assert set(report["peak_memory_mb"]) >= {"reading", "mapping_s", "triangulation_s", "skeleton_cleanup_s"}
    skel = read_skeletons(out / "skeletons.jsonl")
    assert sorted(skel) == list(range(NUM_FRAMES))
    for pid in {p for people in skel.values() for p in people}:
        seen = [f for f in skel if pid in skel[f]]
        rows = (out / "trc" / f"person_{pid}.trc").read_text().splitlines()[6:]
        assert [int(r.split("\t")[0]) - 1 for r in rows] == list(range(min(seen), max(seen) + 1))
    joints = sum(int(np.isfinite(j).all(1).sum()) for people in skel.values() for j in people.values())
    assert len(trimesh.load(out / "joints.ply").vertices) == joints

