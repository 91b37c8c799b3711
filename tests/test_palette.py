"""One colour per identity everywhere: overlays, PLYs, preview and the Rerun recording share palette.py."""
from __future__ import annotations

import numpy as np

from pme_sfm.export.palette import PALETTE, UNMATCHED_RGB, identity_bgr, identity_rgb, identity_rgb_array


def test_identities_get_distinct_colours_and_unmatched_is_grey():
    colours = [identity_rgb(i) for i in range(len(PALETTE))]
    assert len(set(colours)) == len(PALETTE)
    assert UNMATCHED_RGB not in colours and identity_rgb(-1) == identity_rgb(-7) == UNMATCHED_RGB
    assert identity_rgb(len(PALETTE) + 3) == identity_rgb(3)       # cycled
    assert identity_bgr(4) == identity_rgb(4)[::-1]
    np.testing.assert_array_equal(identity_rgb_array([0, -1]), [identity_rgb(0), UNMATCHED_RGB])


def test_joints_ply_uses_the_shared_palette(tmp_path):
    import trimesh

    from pme_sfm.export.outputs import write_joints_ply

    skeletons = {0: {3: np.zeros((17, 3)), 8: np.ones((17, 3))}}
    cloud = trimesh.load(write_joints_ply(tmp_path / "joints.ply", skeletons), process=False)
    colours = {tuple(c[:3]) for c in np.asarray(cloud.colors)}
    assert colours == {identity_rgb(3), identity_rgb(8)}


def test_ply_writers_give_trimesh_bytes():
    """outputs.py writes its PLYs with numpy (export/ply.py): the bytes trimesh exports for the same
    points and frustum meshes."""
    import trimesh

    from pme_sfm.export.ply import mesh_ply, point_cloud_ply

    rng = np.random.default_rng(0)
    for n in (1, 7, 500):
        vertices = rng.normal(size=(n, 3)) * 10
        rgba = rng.integers(0, 256, (n, 4)).astype(np.uint8)
        assert point_cloud_ply(vertices, rgba) == trimesh.PointCloud(vertices, colors=rgba).export(file_type="ply")
        faces = rng.integers(0, n, (2 * n, 3))
        face_rgba = rng.integers(0, 256, (2 * n, 4)).astype(np.uint8)
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, face_colors=face_rgba, process=False)
        assert mesh_ply(vertices, faces, face_rgba) == mesh.export(file_type="ply")
