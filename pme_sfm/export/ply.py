"""Binary PLY files of points and triangle meshes, written with numpy (no I/O here: bytes out).

The bytes are those trimesh 5.2 exports for a PointCloud with RGBA vertex colours and for a Trimesh with
RGBA face colours (tests/test_palette.py compares them on random inputs), without importing trimesh (about 0.9 s of CPU,
networkx included, in every `reconstruct`).
"""
from __future__ import annotations

import numpy as np

_HEADER = "ply\nformat binary_little_endian 1.0\ncomment https://github.com/mikedh/trimesh\n"
_XYZ = "property float x\nproperty float y\nproperty float z\n"
_RGBA = "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n"


def point_cloud_ply(vertices: np.ndarray, rgba: np.ndarray) -> bytes:
    """Vertices [N x 3] (written as float32) coloured by ``rgba`` [N x 4] uint8."""
    n = len(vertices)
    body = np.zeros(n, dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
    body["xyz"], body["rgba"] = np.asarray(vertices, float).reshape(n, 3), np.asarray(rgba).reshape(n, 4)
    header = f"{_HEADER}element vertex {n}\n{_XYZ}{_RGBA}end_header\n"
    return header.encode("ascii") + body.tobytes()


def mesh_ply(vertices: np.ndarray, faces: np.ndarray, face_rgba: np.ndarray) -> bytes:
    """Triangles ``faces`` [F x 3] over ``vertices`` [N x 3] (float32), each coloured by ``face_rgba``
    [F x 4] uint8."""
    n, f = len(vertices), len(faces)
    points = np.asarray(vertices, float).reshape(n, 3).astype("<f4")
    body = np.zeros(f, dtype=[("count", "u1"), ("index", "<i4", 3), ("rgba", "u1", 4)])
    body["count"], body["index"] = 3, np.asarray(faces).reshape(f, 3)
    body["rgba"] = np.asarray(face_rgba).reshape(f, 4)
    header = (f"{_HEADER}element vertex {n}\n{_XYZ}element face {f}\nproperty list uchar int vertex_indices\n"
              f"{_RGBA}end_header\n")
    return header.encode("ascii") + points.tobytes() + body.tobytes()
