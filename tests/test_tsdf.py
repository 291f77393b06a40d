"""TSDF fusion (lgu_recon.recon.tsdf) of the synthetic room's true depth from its true poses: what
open3d fuses must lie on the true surfaces, so that a mesh's error is the poses' and the depth's,
never the fusion's."""

from __future__ import annotations

import numpy as np
import pytest

from lgu_recon import synthetic as syn
from lgu_recon.recon import tsdf

FRAMES = np.arange(0, 24, 4)


@pytest.fixture(scope="module")
def room():
    return syn.render_sequence(n_frames=24, size=(240, 320), seed=0)


def fused_mesh(room):
    import open3d.core as o3c

    w2c = np.linalg.inv(room.c2w_matrices())[FRAMES]
    params = tsdf.TsdfParameters(voxel=0.02, trunc=0.08, depth_max=9.0, rule="test")
    grid = tsdf.integrate(room.depths[FRAMES], room.images[FRAMES], room.intrinsics, w2c, params,
                          tsdf.BLOCK_RESOLUTION, 20000, o3c.Device("CPU:0"))
    return tsdf.extract_mesh(grid, 1.0)


def test_fused_true_depth_lies_on_the_true_surfaces(room):
    """open3d's integrate takes the pixel int(u), int(v) of a voxel's projection; given the true
    intrinsics that fuses every map half a pixel off (measured: median 7.7 mm off the surfaces,
    mean offset (2.5, 4.7, 0.0) mm, with a 2 cm voxel); lookup_intrinsics makes it the nearest."""
    mesh = fused_mesh(room)
    distance = syn.surface_distance(room.scene, mesh.vertices.astype(np.float64))
    assert len(distance) > 100000, len(distance)
    assert np.median(distance) < 0.00026, np.median(distance)  # m; measured 0.17 mm (a 2 cm voxel)
    assert np.percentile(distance, 90) < 0.0053, np.percentile(distance, 90)  # measured 3.5 mm


def test_lookup_intrinsics_move_the_principal_point_by_half_a_pixel():
    k = np.array([277.0, 278.0, 159.5, 119.5])
    np.testing.assert_array_equal(tsdf.lookup_intrinsics(k), [277.0, 278.0, 160.0, 120.0])


def test_merge_duplicate_vertices_keeps_the_surface_connected():
    """Two triangles whose shared corner comes twice: one vertex, the faces remapped in order,
    a face that collapses to a line dropped."""
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [1, 1, 0]], np.float32)
    faces = np.array([[0, 1, 2], [3, 4, 2], [1, 3, 4]], np.int32)  # the last collapses
    rgb = np.arange(15, dtype=np.uint8).reshape(5, 3)
    mesh = tsdf.merge_duplicate_vertices(tsdf.Mesh(v, faces, rgb, np.zeros_like(v)))
    np.testing.assert_array_equal(mesh.vertices, v[[0, 1, 2, 4]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [1, 3, 2]])
    np.testing.assert_array_equal(mesh.rgb, rgb[[0, 1, 2, 4]])


def test_fused_mesh_has_no_duplicate_vertices(room):
    mesh = fused_mesh(room)
    assert len(np.unique(mesh.vertices, axis=0)) == len(mesh.vertices)
