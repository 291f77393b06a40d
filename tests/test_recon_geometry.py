"""PLY files, point sets and the TSDF helpers on small known inputs."""

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh

from lgu_recon.config.options import MapsOptions, SensorOptions
from lgu_recon.geometry import se3
from lgu_recon.io.ply import write_mesh, write_point_cloud
from lgu_recon.recon.pointcloud import (
    PointSet,
    backproject_camera,
    depth_normals,
    keyframe_points,
    voxel_downsample,
)
from lgu_recon.recon.tsdf import (
    Mesh,
    extract_mesh,
    integrate,
    open3d_device,
    remove_small_components,
    tsdf_parameters,
)

INTR = torch.tensor([40.0, 40.0, 15.5, 11.5], dtype=torch.float64)


def test_ply_point_cloud_and_mesh_load_elsewhere(tmp_path):
    rng = np.random.default_rng(0)
    xyz = rng.random((50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    normals = np.tile(np.array([[0, 0, 1]], np.float32), (50, 1))
    write_point_cloud(tmp_path / "p.ply", xyz, rgb, normals)
    cloud = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    np.testing.assert_allclose(np.asarray(cloud.points), xyz, atol=1e-7)  # measured 0, float32
    np.testing.assert_allclose(np.asarray(cloud.colors) * 255, rgb, atol=1e-3)  # measured 0
    np.testing.assert_allclose(np.asarray(cloud.normals), normals)
    faces = np.array([[0, 1, 2], [2, 3, 0]])
    write_mesh(tmp_path / "m.ply", xyz[:4], faces, rgb[:4], normals[:4])
    mesh = trimesh.load(tmp_path / "m.ply", process=False)
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_array_equal(mesh.visual.vertex_colors[:, :3], rgb[:4])
    assert not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ValueError, match="index vertices"):
        write_mesh(tmp_path / "bad.ply", xyz[:2], faces, rgb[:2])


def test_normals_of_a_tilted_plane_face_the_camera():
    # plane z = 2 + 0.5 x in the camera frame: normal ~ (0.5, 0, -1) towards the camera
    v, u = torch.meshgrid(torch.arange(24.0), torch.arange(32.0), indexing="ij")
    x = (u - INTR[2]) / INTR[0]
    depth = (2.0 / (1 - 0.5 * x))[None].double()
    points = backproject_camera(depth, INTR)
    # measured 1.4e-7 (within the default rtol 1e-7): the depth is made in float32, float rounding
    np.testing.assert_allclose(points[0, ..., 2], 2.0 + 0.5 * points[0, ..., 0], atol=1e-9)
    valid = torch.ones_like(depth, dtype=torch.bool)
    valid[0, 10, 10] = False
    n = depth_normals(points, valid)
    expected = torch.tensor([0.5, 0.0, -1.0], dtype=torch.float64) / np.sqrt(1.25)
    # central differences inside, one-sided at the border and next to the hole
    # measured 1.8e-6 (differences of the float32-made depth)
    torch.testing.assert_close(n[valid], expected.expand(24 * 32 - 1, 3), atol=2.7e-6, rtol=0)
    assert (n * points).sum(-1).max() < 0  # facing the camera
    lone = torch.zeros_like(valid)
    lone[0, 3, 3] = True  # an isolated pixel: the viewing ray
    ray = -points[0, 3, 3] / points[0, 3, 3].norm()
    torch.testing.assert_close(depth_normals(points, lone)[0, 3, 3], ray, atol=1e-12, rtol=0)  # 0


def test_keyframe_points_are_in_the_world_and_downsampled():
    depth = torch.full((2, 24, 32), 2.0, dtype=torch.float64)
    c2w = se3.identity((2,), dtype=torch.float64)
    c2w[1, 2] = 1.0  # the second camera is 1 m ahead: its wall is at z = 3
    images = torch.full((2, 24, 32, 3), 200, dtype=torch.uint8)
    mask = torch.ones(2, 24, 32, dtype=torch.bool)
    mask[1, :12] = False
    pts = keyframe_points(depth, mask, c2w, images, INTR)
    assert len(pts) == 24 * 32 + 12 * 32
    assert set(np.round(pts.xyz[:, 2], 6)) == {2.0, 3.0}
    # measured 0, float32 rounding
    np.testing.assert_allclose(pts.normals, np.tile([[0, 0, -1]], (len(pts), 1)), atol=1e-6)
    down = voxel_downsample(pts, 0.2)
    assert 0 < len(down) < len(pts) and (down.rgb == 200).all()
    # measured 0, float32 rounding
    np.testing.assert_allclose(np.linalg.norm(down.normals, axis=1), 1.0, rtol=0, atol=1e-6)
    assert len(voxel_downsample(PointSet(np.zeros((0, 3)), np.zeros((0, 3), np.uint8),
                                         np.zeros((0, 3), np.float32)), 0.1)) == 0


def test_tsdf_parameters_follow_the_scene_or_the_metric_default():
    values = np.array([1.0, 2.0, 3.0, 9.0])
    mono = tsdf_parameters(values, 100.0, metric=False, options=MapsOptions())
    assert mono.voxel == pytest.approx(3.0 * 2.5 / 100.0)
    assert mono.trunc == pytest.approx(4 * mono.voxel)
    assert mono.depth_max == pytest.approx(9.0 + mono.trunc)
    assert tsdf_parameters(values, 100.0, True, MapsOptions()).voxel == 0.01  # no noise model
    given = tsdf_parameters(values, 100.0, True, MapsOptions(tsdf_voxel=0.1, tsdf_depth_max=4.0))
    assert given.voxel == 0.1 and given.depth_max == pytest.approx(4.4)
    scaled = tsdf_parameters(values * 10, 100.0, False, MapsOptions())
    assert scaled.voxel == pytest.approx(10 * mono.voxel)


def test_tsdf_parameters_of_sensor_depth_hold_its_noise():
    """The truncation holds 1.5 deviations of the sensor noise at the 0.8 quantile of the depth,
    the voxel a quarter of it but at least 1 cm, and depth noisier than truncation / 1.5 is out."""
    sensor = SensorOptions()
    values = np.linspace(1.0, 8.0, 1001)  # 0.8 quantile: 6.6 m, sigma 7.07 cm
    far = tsdf_parameters(values, 100.0, True, MapsOptions(), sensor)
    sigma = 0.001 + 0.0016 * 6.6 ** 2
    assert far.trunc == pytest.approx(1.5 * sigma) and far.voxel == pytest.approx(far.trunc / 4)
    assert far.depth_max == pytest.approx(6.6)  # where sigma = trunc / 1.5
    assert "quantile" in far.rule and "truncation" in far.depth_rule
    near = tsdf_parameters(values / 4, 100.0, True, MapsOptions(), sensor)  # sigma(1.65 m) 5.4 mm
    assert near.voxel == 0.01 and near.trunc == pytest.approx(0.04)
    # 1 cm voxel: the 4 cm truncation holds sigma <= 2.67 cm, to 4.03 m: beyond every depth here
    assert near.depth_max == pytest.approx(2.0 + 0.04) and near.depth_rule == "the largest depth"
    given = tsdf_parameters(values, 100.0, True, MapsOptions(tsdf_depth_max=3.0), sensor)
    assert given.depth_max == pytest.approx(3.0 + given.trunc) and given.depth_rule == "given"


def test_sensor_options_name_their_errors():
    assert SensorOptions().depth_at_sigma(0.001 + 0.0016 * 25) == pytest.approx(5.0)
    assert SensorOptions().depth_at_sigma(0.0005) == 0.0
    with pytest.raises(ValueError, match="sensor.range_max"):
        SensorOptions(range_max=0)
    with pytest.raises(ValueError, match="sensor.sigma0"):
        SensorOptions(sigma0=-1)
    with pytest.raises(ValueError, match="tsdf_fuse_quantile"):
        MapsOptions(tsdf_fuse_quantile=0).check()


def test_tsdf_of_a_wall_is_flat():
    H, W = 24, 32
    depth = np.full((3, H, W), 2.0, np.float32)
    images = np.full((3, H, W, 3), 128, np.uint8)
    c2w = se3.identity((3,), dtype=torch.float64)
    c2w[:, 0] = torch.tensor([-0.1, 0.0, 0.1])
    w2c = se3.to_matrix(se3.inv(c2w)).numpy()
    params = tsdf_parameters(depth.reshape(-1), 40.0, True, MapsOptions(tsdf_voxel=0.05))
    device, note = open3d_device("cpu")
    grid = integrate(depth, images, INTR.numpy(), w2c, params, 8, 64, device)
    mesh = extract_mesh(grid, 2.0)
    assert len(mesh.faces) > 760  # measured 1144
    np.testing.assert_allclose(mesh.vertices[:, 2], 2.0, rtol=0, atol=1e-5)  # measured 0, float32
    assert np.abs(mesh.rgb.astype(int) - 128).max() <= 1  # measured 0; 1 = uint8 rounding
    assert note is None


def test_open3d_device_falls_back_when_cuda_is_missing():
    import open3d.core as o3c

    device, note = open3d_device("cuda:7")
    if o3c.cuda.device_count() > 7:
        pytest.skip("a machine with 8 GPUs")
    assert str(device) == "CPU:0" and "CUDA" in note


def test_small_components_are_removed():
    # a big strip of 40 triangles and a lone triangle far away
    top = np.arange(21)
    strip = [[i, i + 1, 21 + i] for i in top[:-1]] + [[i + 1, 22 + i, 21 + i] for i in top[:-1]]
    vertices = np.concatenate([np.stack([top, np.zeros(21), np.zeros(21)], 1),
                               np.stack([top, np.ones(21), np.zeros(21)], 1),
                               [[100, 0, 0], [101, 0, 0], [100, 1, 0]]]).astype(np.float32)
    faces = np.array(strip + [[42, 43, 44]], np.int32)
    mesh = Mesh(vertices, faces, np.zeros_like(vertices, dtype=np.uint8), np.zeros_like(vertices))
    kept, removed = remove_small_components(mesh, 0.05)
    assert removed == 1 and len(kept.faces) == 40 and len(kept.vertices) == 42
    assert kept.faces.max() == 41 and kept.vertices[:, 0].max() == 20
    same, none = remove_small_components(mesh, 0.01)
    assert none == 0 and len(same.faces) == 41


def test_voxel_grows_to_fit_the_memory_budget():
    from lgu_recon.recon.tsdf import fit_memory

    depth = np.full((1, 24, 32), 2.0, np.float32)
    w2c = np.eye(4)[None]
    params = tsdf_parameters(depth.reshape(-1), 40.0, True, MapsOptions(tsdf_voxel=0.01))
    device, _ = open3d_device("cpu")
    fine, blocks = fit_memory(depth, INTR.numpy(), w2c, params, MapsOptions(), device)
    assert fine.voxel == 0.01 and blocks > 0
    budget = MapsOptions(tsdf_max_memory_mb=blocks * 8 ** 3 * 20 / 2 ** 20 / 4)
    coarse, fewer = fit_memory(depth, INTR.numpy(), w2c, params, budget, device)
    assert coarse.voxel > 0.015 and fewer * 8 ** 3 * 20 / 2 ** 20 <= budget.tsdf_max_memory_mb
    assert coarse.trunc == pytest.approx(4 * coarse.voxel) and "grown" in coarse.rule
