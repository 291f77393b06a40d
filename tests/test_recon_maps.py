"""The maps stage end to end on the synthetic room with ground-truth tracking.

Poses and depth are exact (``tests/helpers/oracle.py``), so the measured errors belong to the
maps stage alone: grid reduction and upsampling of the depth, the filter, and the TSDF.

Bars, relative to the room's diagonal ``D`` (12.6 m), measured over the mesh (accuracy: mesh
samples to the true surface) and over the surface the keyframes see (completeness: back-projected
true depth to the mesh samples):

- RGB-D (metric, sensor depth): accuracy mean < 0.1 % D (1.3 cm), 90th percentile < 0.2 % D;
  completeness median < 0.25 % D.
- monocular (depth only from the 1/8 grid, world moved by a Sim3 and moved back): accuracy mean
  < 0.3 % D (3.8 cm), median < 0.1 % D; completeness median < 0.3 % D.
"""

import dataclasses
import json
import logging

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from lgu_recon import synthetic as syn
from lgu_recon.geometry import se3
from lgu_recon.config.options import MapsOptions, SensorOptions
from lgu_recon.io.sensor_depth import depth_edges
from lgu_recon.recon.maps import build_maps
from helpers.oracle import ground_truth_inputs, undo_sim3

LOG = logging.getLogger("test_recon_maps")
N_FRAMES, SIZE = 24, (240, 320)
KEYFRAMES = np.arange(0, N_FRAMES, 3)
DIAGONAL = float(np.linalg.norm([syn.ROOM_X[1] - syn.ROOM_X[0], syn.FLOOR_Y - syn.CEILING_Y,
                                 syn.ROOM_Z[1] - syn.ROOM_Z[0]]))
SIM3 = (0.37, se3.exp(torch.tensor([0.3, -1.0, 2.0, 0.2, -0.5, 0.1], dtype=torch.float64)).numpy())


@pytest.fixture(scope="module")
def scene():
    return syn.render_sequence(n_frames=N_FRAMES, size=SIZE, seed=0)


def _first(scene, n):
    """The first ``n`` frames of a synthetic sequence (for the cheaper checks)."""
    return dataclasses.replace(scene, images=scene.images[:n], depths=scene.depths[:n],
                               poses_c2w=scene.poses_c2w[:n], timestamps=scene.timestamps[:n])


def _run(scene, out, metric, keyframes=KEYFRAMES, **options):
    result, seq = ground_truth_inputs(scene, keyframes, metric, None if metric else SIM3)
    out.mkdir(parents=True, exist_ok=True)
    report = build_maps(result, seq, MapsOptions(**options), out, LOG)
    json.dumps(report)  # the report is JSON-ready
    return report


@pytest.fixture(scope="module")
def rgbd(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("rgbd")
    return out, _run(scene, out, metric=True)


@pytest.fixture(scope="module")
def mono(scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("mono")
    return out, _run(scene, out, metric=False)


def _visible_surface(scene, n=20000):
    """True surface points the keyframes see: their exact depth, back-projected."""
    T = scene.c2w_matrices()
    points = np.concatenate([syn.backproject(scene.depths[k], T[k], scene.intrinsics).reshape(-1, 3)
                             for k in KEYFRAMES])
    return points[np.random.default_rng(0).permutation(len(points))[:n]]


def _chamfer(scene, mesh_path, to_world=lambda p: p):
    """Accuracy (mesh -> true surface) and completeness (seen surface -> mesh) distances (m)."""
    mesh = trimesh.load(mesh_path)
    samples = to_world(np.asarray(trimesh.sample.sample_surface(mesh, 30000, seed=0)[0]))
    accuracy = syn.surface_distance(scene.scene, samples[:15000])
    completeness = cKDTree(samples).query(_visible_surface(scene))[0]
    return accuracy, completeness


def test_rgbd_mesh_is_close_to_the_surface(scene, rgbd):
    out, report = rgbd
    assert report["message"] is None
    # every frame's sensor depth, the grid from its noise model
    assert report["mesh"]["depth"] == f"sensor depth of {N_FRAMES} placed frames"
    assert "quantile" in report["mesh"]["voxel_rule"]
    acc, comp = _chamfer(scene, out / "mesh.ply")
    assert acc.mean() < 0.001 * DIAGONAL
    assert np.percentile(acc, 90) < 0.002 * DIAGONAL
    assert np.median(comp) < 0.0025 * DIAGONAL


def test_mono_mesh_after_sim3_is_close_to_the_surface(scene, mono):
    out, report = mono
    assert report["message"] is None
    assert report["depth"]["source"].startswith("estimate")
    assert "median depth" in report["mesh"]["voxel_rule"]
    acc, comp = _chamfer(scene, out / "mesh.ply", lambda p: undo_sim3(SIM3, p))
    assert acc.mean() < 0.003 * DIAGONAL
    assert np.median(acc) < 0.001 * DIAGONAL
    assert np.median(comp) < 0.003 * DIAGONAL


@pytest.mark.parametrize("run", ["rgbd", "mono"])
def test_ply_files_load_in_trimesh_and_open3d(run, request):
    out, report = request.getfixturevalue(run)
    points = trimesh.load(out / "points.ply")
    assert len(points.vertices) == report["points"]["count"] > 10000
    assert points.colors.shape == (len(points.vertices), 4)
    mesh = trimesh.load(out / "mesh.ply")
    assert len(mesh.faces) == report["mesh"]["triangles"] > 10000
    assert len(mesh.vertices) == report["mesh"]["vertices"]
    assert mesh.visual.vertex_colors.std() > 10  # textured, not one colour
    cloud = o3d.io.read_point_cloud(str(out / "points.ply"))
    assert len(cloud.points) == report["points"]["count"]
    assert cloud.has_normals() and cloud.has_colors()
    normals = np.asarray(cloud.normals)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)
    o3d_mesh = o3d.io.read_triangle_mesh(str(out / "mesh.ply"))
    assert len(o3d_mesh.triangles) == report["mesh"]["triangles"]
    assert o3d_mesh.has_vertex_colors()


def test_points_face_the_cameras(scene, rgbd):
    out, _ = rgbd
    cloud = o3d.io.read_point_cloud(str(out / "points.ply"))
    xyz, normals = np.asarray(cloud.points), np.asarray(cloud.normals)
    centres = scene.poses_c2w[KEYFRAMES, :3]
    nearest = centres[cKDTree(centres).query(xyz)[1]]
    assert np.mean(((nearest - xyz) * normals).sum(1) > 0) > 0.95


def test_report_has_stage_timings_and_counts(scene, rgbd):
    out, report = rgbd
    assert set(report["timings_s"]) >= {"depth", "filter", "points", "mesh"}
    assert report["points"]["count"] > 0 and report["mesh"]["triangles"] > 0
    assert report["mesh"]["components_removed"] >= 0
    # the mesh's figures against trimesh's own on the file
    mesh = trimesh.load(out / "mesh.ply")
    assert report["mesh"]["area"] == pytest.approx(mesh.area, rel=1e-4)
    np.testing.assert_allclose(report["mesh"]["extent"], mesh.extents, atol=1e-4)
    # every frame fused, the depth within depth_max and off the depth edges counted
    assert report["mesh"]["maps_fused"] == N_FRAMES
    depths = np.stack([np.where(depth_edges(d, SensorOptions()), 0, d) for d in scene.depths])
    within = (depths > 0) & (depths <= report["mesh"]["depth_max"])
    assert report["mesh"]["fused_fraction"] == pytest.approx(within.mean(), abs=1e-4)
    assert report["mesh"]["fused_of_valid"] == pytest.approx(within.sum() / (depths > 0).sum(), abs=1e-4)
    assert report["mesh"]["edges_dropped"] == pytest.approx((depths == 0).mean(), abs=1e-4)
    assert report["mesh"]["edges_dropped"] > 0.02  # the true depth has none missing


def test_flying_pixels_are_rejected_by_the_filter(scene, tmp_path):
    """Sensor depth with flying pixels at every depth edge (3.3 % of the pixels): the multi-view
    filter keeps them out of the points, and the mesh is as accurate as from the true depth.
    (Masking depth edges before, measured: points worse, 1.8 mm mean, as the masked pixels then
    take the grid's blurred estimate, and the ATE 2.5x worse; so nothing masks them.)"""
    rng = np.random.default_rng(0)
    noisy = dataclasses.replace(scene, depths=np.stack([syn.flying_pixels(d, rng) for d in scene.depths]))
    _run(noisy, tmp_path, metric=True)
    points = np.asarray(trimesh.load(tmp_path / "points.ply").vertices, np.float64)
    off = syn.surface_distance(scene.scene, points)
    # m; measured mean 1.3 mm, 99th percentile 1.55 cm (0 and 0 from the true depth)
    assert off.mean() < 0.002 and np.percentile(off, 99) < 0.023, (off.mean(), np.percentile(off, 99))
    accuracy, _ = _chamfer(scene, tmp_path / "mesh.ply")
    assert accuracy.mean() < 0.0102, accuracy.mean()  # m; measured 6.8 mm (6.9 mm from the true depth)


def test_no_valid_depth_is_reported_not_raised(scene, tmp_path):
    result, seq = ground_truth_inputs(_first(scene, 8), KEYFRAMES[:3], metric=False)
    result.keyframe_disps = torch.zeros_like(result.keyframe_disps)
    report = build_maps(result, seq, MapsOptions(), tmp_path, LOG)
    assert "no depth survived" in report["message"]
    assert "no valid inverse depth" in report["message"]
    assert not (tmp_path / "mesh.ply").exists() and not (tmp_path / "points.ply").exists()


def test_a_keyframe_without_depth_is_left_out_of_the_mesh(scene, tmp_path):
    """open3d aborts on a depth map that touches no voxel; such a keyframe is skipped."""
    result, seq = ground_truth_inputs(_first(scene, 12), KEYFRAMES[:4], metric=False)
    result.keyframe_disps[1] = 0
    report = build_maps(result, seq, MapsOptions(), tmp_path, LOG)
    assert report["mesh"]["triangles"] > 0 and (tmp_path / "mesh.ply").is_file()
    assert report["mesh"]["maps_fused"] == 3


def test_fusion_skips_maps_that_touch_no_block():
    """An empty map, and one whose only pixel is off the lattice open3d samples blocks from, are
    left out instead of aborting the fusion."""
    import open3d.core as o3c

    from lgu_recon.recon.tsdf import TsdfParameters, count_blocks, integrate

    depths = np.zeros((3, 16, 16), np.float32)
    depths[0] = 1.0
    depths[2, 1, 1] = 1.0
    images = np.zeros((3, 16, 16, 3), np.uint8)
    params = TsdfParameters(voxel=0.05, trunc=0.2, depth_max=2.0, rule="given")
    w2c, K = np.repeat(np.eye(4)[None], 3, 0), np.array([16.0, 16.0, 7.5, 7.5])
    blocks = count_blocks(depths, K, w2c, params, 8, o3c.Device("CPU:0"))
    assert blocks == count_blocks(depths[:1], K, w2c[:1], params, 8, o3c.Device("CPU:0")) > 0
    grid = integrate(depths, images, K, w2c, params, 8, blocks + 16, o3c.Device("CPU:0"))
    assert grid.hashmap().size() == blocks


def test_single_keyframe_is_reported(scene, tmp_path):
    result, seq = ground_truth_inputs(_first(scene, 4), KEYFRAMES[:1], metric=False)
    report = build_maps(result, seq, MapsOptions(mesh=False), tmp_path, LOG)
    assert "single keyframe" in report["message"]


def test_depth_export(scene, tmp_path):
    """A monocular run saves the depth it estimated (the 1/8-grid state, upsampled and filtered)
    in its own scale: compared with the true depth times the run's scale."""
    keyframes = KEYFRAMES[:4]
    report = _run(_first(scene, 12), tmp_path, metric=False, keyframes=keyframes, mesh=False,
                  save_depth="npy")
    assert sorted(p.name for p in (tmp_path / "depth").iterdir()) == [f"{k:06d}.npy" for k in keyframes]
    depth = np.load(tmp_path / "depth" / "000003.npy")
    assert depth.shape == SIZE and depth.dtype == np.float32
    k = 1  # keyframe 1 is frame 3
    valid = depth > 0
    rel = np.abs(depth[valid] / (SIM3[0] * scene.depths[KEYFRAMES[k]][valid]) - 1.0)
    assert valid.mean() > 0.39  # measured 0.59 (the filter keeps depth that 2 neighbours confirm)
    # measured median 1.0e-4, 90th percentile 0.0127 (the grid blurs depth edges)
    assert np.median(rel) < 1.5e-4 and np.percentile(rel, 90) < 0.019
    assert not (tmp_path / "mesh.ply").exists() and "mesh" not in report


def test_invalid_options_are_named():
    with pytest.raises(ValueError, match="colmap_format"):
        MapsOptions(colmap_format="json").check()
    with pytest.raises(ValueError, match="save_depth"):
        MapsOptions(save_depth="tiff").check()


@pytest.fixture(scope="module")
def noisy_scene(scene):
    """The room with a Kinect-class sensor's depth (noise growing with depth, holes at grazing
    incidence; seeded)."""
    rng = np.random.default_rng(0)
    depths = np.stack([syn.sensor_depth(d, scene.intrinsics, rng, syn.DepthNoise()) for d in scene.depths])
    return dataclasses.replace(scene, depths=depths)


RIGID = (1.0, SIM3[1])
"""A rigid move of the world: the room's walls no longer lie along the voxel grid's axes (along
them, marching cubes meets the noise on one axis only, which flatters the mesh: measured 3.3 mm
against 6.6 mm off the true surfaces, the keyframes' filtered noisy depth, true poses)."""


# frames fused: (median distance bound (m), area bound (m^2)); measured keyframes 3.80 mm and
# 18.6 m^2, all 2.75 mm and 35.7 m^2 (voxel 2.1 and 2.3 cm, depth fused to 5.8 and 6.2 m)
NOISY_MESH = {"keyframes": (0.0057, 12.4), "all": (0.0041, 23.8)}


@pytest.mark.parametrize("frames", sorted(NOISY_MESH))
def test_noisy_sensor_depth_mesh(scene, noisy_scene, frames, tmp_path):
    """Every frame's noisy depth averages in the TSDF, the far depth whose noise exceeds the
    truncation is left out; the keyframes' filtered depth alone is noisier and covers less."""
    result, seq = ground_truth_inputs(noisy_scene, KEYFRAMES, True, RIGID)
    report = build_maps(result, seq, MapsOptions(tsdf_frames=frames), tmp_path, LOG)
    vertices = np.asarray(trimesh.load(tmp_path / "mesh.ply").vertices, np.float64)
    off = syn.surface_distance(scene.scene, undo_sim3(RIGID, vertices))
    median, area = NOISY_MESH[frames]
    assert np.median(off) < median, np.median(off)
    assert report["mesh"]["area"] > area, report["mesh"]["area"]
    assert report["mesh"]["depth_max_rule"] == "sensor sigma within the truncation / 1.5"
