"""Binary little-endian PLY files for point clouds and triangle meshes, written atomically.

Point clouds hold ``x y z`` (float32), ``nx ny nz`` (float32, optional) and ``red green blue``
(uint8) per vertex; meshes add a face list ``vertex_indices`` (uchar count, int32 indices).
These are the property names trimesh, open3d, MeshLab and CloudCompare read.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lgu_recon.io.atomic import write_bytes_atomic


def _vertex_table(xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    """Structured vertex records ``(N,)`` in the order of the header from :func:`_vertex_header`."""
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    table = np.empty(len(xyz), dtype=fields)
    for k, name in enumerate("xyz"):
        table[name] = xyz[:, k]
    if normals is not None:
        for k, name in enumerate(("nx", "ny", "nz")):
            table[name] = normals[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        table[name] = rgb[:, k]
    return table


def _vertex_header(n: int, normals: bool) -> list[str]:
    lines = [f"element vertex {n}", "property float x", "property float y", "property float z"]
    if normals:
        lines += ["property float nx", "property float ny", "property float nz"]
    lines += ["property uchar red", "property uchar green", "property uchar blue"]
    return lines


def _check(xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray | None) -> None:
    n = len(xyz)
    bad_normals = normals is not None and normals.shape != (n, 3)
    if xyz.shape != (n, 3) or rgb.shape != (n, 3) or bad_normals:
        raise ValueError(f"PLY vertex arrays must be (N, 3): xyz {xyz.shape}, rgb {rgb.shape}, "
                         f"normals {None if normals is None else normals.shape}")


def point_cloud_ply(xyz: np.ndarray, rgb: np.ndarray, normals: np.ndarray | None = None) -> bytes:
    """PLY bytes of a point cloud: ``xyz (N, 3)``, ``rgb (N, 3) uint8``, ``normals (N, 3)``."""
    _check(xyz, rgb, normals)
    header = ["ply", "format binary_little_endian 1.0", "comment written by lgu-recon",
              *_vertex_header(len(xyz), normals is not None), "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + _vertex_table(xyz, rgb, normals).tobytes()


def mesh_ply(vertices: np.ndarray, faces: np.ndarray, rgb: np.ndarray,
             normals: np.ndarray | None = None) -> bytes:
    """PLY bytes of a triangle mesh: ``vertices (N, 3)``, ``faces (F, 3)`` vertex indices,
    per-vertex ``rgb (N, 3) uint8`` and ``normals (N, 3)``."""
    _check(vertices, rgb, normals)
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError("faces index vertices that do not exist")
    header = ["ply", "format binary_little_endian 1.0", "comment written by lgu-recon",
              *_vertex_header(len(vertices), normals is not None),
              f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    face_table = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_table["n"] = 3
    face_table["v"] = faces
    return (("\n".join(header) + "\n").encode("ascii")
            + _vertex_table(vertices, rgb, normals).tobytes() + face_table.tobytes())


def write_point_cloud(path: Path, xyz: np.ndarray, rgb: np.ndarray,
                      normals: np.ndarray | None = None) -> None:
    """Write a point cloud PLY atomically (see :func:`point_cloud_ply`)."""
    write_bytes_atomic(path, point_cloud_ply(xyz, rgb, normals))


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray, rgb: np.ndarray,
               normals: np.ndarray | None = None) -> None:
    """Write a triangle mesh PLY atomically (see :func:`mesh_ply`)."""
    write_bytes_atomic(path, mesh_ply(vertices, faces, rgb, normals))
