"""TSDF fusion of depth maps into open3d's tensor ``VoxelBlockGrid``, and mesh extraction.

open3d 0.20.0's legacy ``ScalableTSDFVolume`` integrates nothing (0 vertices whatever the
settings), so this module uses ``open3d.t.geometry.VoxelBlockGrid`` on a CPU or CUDA device.

Settings: the ``tsdf_*`` / ``mesh_*`` fields of :class:`~lgu_recon.config.options.MapsOptions`
(:func:`tsdf_parameters`).  Monocular input, whose scale is arbitrary: the voxel is
``tsdf_voxel_px`` pixel footprints at the median depth (``tsdf_voxel_px * median_depth / fx``),
every depth fused.  Sensor depth (RGB-D): its noise ``sigma(z)`` grows with the depth
(:class:`~lgu_recon.config.options.SensorOptions`), and where it exceeds the truncation the
averaged signed distances are clipped and the surface lies wherever the noise put it (measured
on the synthetic room, every frame's sensor depth: a mesh 8.3 mm off the true surfaces, 2.9 mm
with the far depth left out).  So the truncation holds ``tsdf_noise_sigmas`` deviations of the
noise at the ``tsdf_fuse_quantile`` quantile of the depth, the voxel is a
``tsdf_trunc_voxels``-th of it but at least ``tsdf_voxel_metric``, and depth whose deviation
exceeds the truncation over ``tsdf_noise_sigmas`` is not fused.  ``tsdf_voxel`` /
``tsdf_depth_max`` override the rule.  When the grid would need more than
``tsdf_max_memory_mb`` the voxel grows until it fits (reported, never silent).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from lgu_recon.config.options import MapsOptions, SensorOptions

ATTR_BYTES = 4 + 4 + 12
"""Bytes per voxel: tsdf, weight (float32) and colour (3 x float32)."""

BLOCK_RESOLUTION = 8
"""Voxels per side of a block of the ``VoxelBlockGrid``."""

MAX_GROWTHS = 6
"""How often :func:`fit_memory` may grow the voxel."""

TOUCH_STRIDE = 4
"""open3d's ``compute_unique_block_coordinates`` reads every 4th pixel of a depth map (its
``down_factor`` in ``VoxelBlockGrid::GetUniqueBlockCoordinates``)."""


@dataclass
class TsdfParameters:
    """The resolved fusion parameters, for the grid and the report."""

    voxel: float
    trunc: float
    depth_max: float
    rule: str
    depth_rule: str = "the largest depth"


@dataclass
class Mesh:
    """``vertices (V, 3)`` float32, ``faces (F, 3)`` int32, ``rgb (V, 3)`` uint8 and
    ``normals (V, 3)`` float32."""

    vertices: np.ndarray
    faces: np.ndarray
    rgb: np.ndarray
    normals: np.ndarray


def tsdf_parameters(depth_values: np.ndarray, fx: float, metric: bool, options: MapsOptions,
                    sensor: SensorOptions | None = None) -> TsdfParameters:
    """Voxel, truncation and depth range from the valid depth values ``(n,)`` (non-empty);
    ``sensor`` is the noise model of sensor depth (None: estimated depth, fused to its largest)."""
    k = options.tsdf_noise_sigmas
    if options.tsdf_voxel is not None:
        voxel, rule = float(options.tsdf_voxel), "given"
    elif metric and sensor is not None:
        z_ref = float(np.quantile(depth_values, options.tsdf_fuse_quantile))
        voxel = max(options.tsdf_voxel_metric, k * float(sensor.sigma(z_ref)) / options.tsdf_trunc_voxels)
        rule = (f"truncation {k:g} sensor sigma at the {options.tsdf_fuse_quantile:g} quantile "
                f"of the depth ({z_ref:.3g} m), voxel at least {options.tsdf_voxel_metric:g}")
    elif metric:
        voxel, rule = options.tsdf_voxel_metric, "metric default"
    else:
        voxel = options.tsdf_voxel_px * float(np.median(depth_values)) / fx
        rule = f"{options.tsdf_voxel_px:g} px at the median depth"
    trunc = options.tsdf_trunc_voxels * voxel
    largest = float(depth_values.max())
    if options.tsdf_depth_max is not None:
        return TsdfParameters(voxel, trunc, options.tsdf_depth_max + trunc, rule, "given")
    if sensor is not None:
        noise_max = sensor.depth_at_sigma(trunc / k)
        if noise_max < largest:
            return TsdfParameters(voxel, trunc, noise_max, rule,
                                  f"sensor sigma within the truncation / {k:g}")
    return TsdfParameters(voxel, trunc, largest + trunc, rule)


def open3d_device(device: str):
    """open3d device for a torch-style name (``cpu``, ``cuda``, ``cuda:1``); CPU when open3d has
    no usable CUDA device.  Returns ``(device, note)``, the note saying why CPU was used."""
    import open3d.core as o3c

    name = str(device)
    if not name.startswith("cuda"):
        return o3c.Device("CPU:0"), None
    index = int(name.split(":")[1]) if ":" in name else 0
    if o3c.cuda.is_available() and index < o3c.cuda.device_count():
        return o3c.Device(f"CUDA:{index}"), None
    return o3c.Device("CPU:0"), f"open3d has no CUDA device {index}; TSDF fused on the CPU"


def _camera_tensors(intrinsics: np.ndarray, w2c: np.ndarray):
    import open3d.core as o3c

    fx, fy, cx, cy = (float(v) for v in intrinsics)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    return o3c.Tensor(K), o3c.Tensor(np.ascontiguousarray(w2c, dtype=np.float64))


def _grid(voxel: float, block_resolution: int, block_count: int, device):
    import open3d as o3d
    import open3d.core as o3c

    return o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight", "color"), (o3c.float32, o3c.float32, o3c.float32), ((1,), (1,), (3,)),
        voxel_size=float(voxel), block_resolution=block_resolution, block_count=block_count,
        device=device)


def fusable(depths, depth_max: float) -> np.ndarray:
    """``(K,) bool``: which depth maps (``K`` of ``(H, W)``) touch a voxel block; open3d aborts on
    one that does not (a keyframe whose depth the filter rejected everywhere, or nearly: open3d
    finds the blocks from every :data:`TOUCH_STRIDE`-th pixel of each row and column only)."""
    return np.array([bool(((s > 0) & (s <= depth_max)).any())
                     for s in (d[::TOUCH_STRIDE, ::TOUCH_STRIDE] for d in depths)], dtype=bool)


def _fusable(depths, *per_map, depth_max: float):
    """``zip(depths, *per_map)`` without the maps that are not :func:`fusable`."""
    for ok, depth, *rest in zip(fusable(depths, depth_max), depths, *per_map):
        if ok:
            yield depth, *rest


def count_blocks(depths, intrinsics: np.ndarray, w2c: np.ndarray,
                 params: TsdfParameters, block_resolution: int, device) -> int:
    """Number of distinct voxel blocks the depth maps (``K`` of ``(H, W)``) touch."""
    import open3d as o3d
    import open3d.core as o3c

    grid = _grid(params.voxel, block_resolution, 1, device)
    coords = []
    for depth, pose in _fusable(depths, w2c, depth_max=params.depth_max):
        K, ext = _camera_tensors(intrinsics, pose)
        image = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, np.float32))).to(device)
        coords.append(grid.compute_unique_block_coordinates(
            image, K, ext, 1.0, params.depth_max, params.trunc / params.voxel).cpu().numpy())
    return len(np.unique(np.concatenate(coords), axis=0)) if coords else 0


def fit_memory(depths, intrinsics: np.ndarray, w2c: np.ndarray,
               params: TsdfParameters, options: MapsOptions, device) -> tuple[TsdfParameters, int]:
    """``params`` with the voxel grown (and truncation with it) until the grid fits
    ``options.tsdf_max_memory_mb`` (at most :data:`MAX_GROWTHS` times); returns the parameters and
    their block count."""
    block_bytes = BLOCK_RESOLUTION ** 3 * ATTR_BYTES
    blocks = count_blocks(depths, intrinsics, w2c, params, BLOCK_RESOLUTION, device)
    for _ in range(MAX_GROWTHS):
        mb = blocks * block_bytes / 2 ** 20
        if mb <= options.tsdf_max_memory_mb:
            break
        grow = 1.1 * math.sqrt(mb / options.tsdf_max_memory_mb)  # blocks ~ surface / voxel^2
        params = TsdfParameters(voxel=params.voxel * grow, trunc=params.trunc * grow,
                                depth_max=params.depth_max, rule=params.rule + f", grown "
                                f"x{grow:.2f} to fit {options.tsdf_max_memory_mb:g} MB",
                                depth_rule=params.depth_rule)
        blocks = count_blocks(depths, intrinsics, w2c, params, BLOCK_RESOLUTION, device)
    return params, blocks


def integrate(depths, images, intrinsics: np.ndarray, w2c: np.ndarray,
              params: TsdfParameters, block_resolution: int, block_count: int, device):
    """Fuse ``K`` depth maps ``(H, W)`` float32 (0 = invalid; a ``(K, H, W)`` array or a list)
    with ``K`` images ``(H, W, 3) uint8`` seen from world-to-camera ``w2c (K, 4, 4)`` into a new
    ``VoxelBlockGrid`` on ``device`` (maps that are not :func:`fusable` are skipped)."""
    import open3d as o3d
    import open3d.core as o3c

    grid = _grid(params.voxel, block_resolution, max(block_count, 1), device)
    mult = params.trunc / params.voxel
    for depth, image, pose in _fusable(depths, images, w2c, depth_max=params.depth_max):
        K, ext = _camera_tensors(intrinsics, pose)
        K_lookup, _ = _camera_tensors(lookup_intrinsics(intrinsics), pose)
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, np.float32))).to(device)
        colour = np.ascontiguousarray(image, np.float32) / 255.0
        c = o3d.t.geometry.Image(o3c.Tensor(colour)).to(device)
        coords = grid.compute_unique_block_coordinates(d, K, ext, 1.0, params.depth_max, mult)
        grid.integrate(coords, d, c, K_lookup, K_lookup, ext, 1.0, params.depth_max, mult)
    return grid


def lookup_intrinsics(intrinsics: np.ndarray) -> np.ndarray:
    """``[fx fy cx + 0.5 cy + 0.5]``: what ``VoxelBlockGrid.integrate`` must be given for the
    depth and colour of the pixel *nearest* each voxel's projection.  open3d (0.20,
    ``VoxelBlockGridImpl.h``) takes the pixel ``int(u), int(v)``, truncating instead of rounding,
    which with the true intrinsics fuses every map half a pixel off (measured on the synthetic
    room with true depth and poses, 1 cm voxel: the mesh a median 8.1 mm off the true surfaces,
    a mean offset of (2.6, 4.5) mm; shifted, see tests/test_tsdf.py)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return np.array([fx, fy, cx + 0.5, cy + 0.5])


def extract_mesh(grid, min_weight: float) -> Mesh:
    """The zero level set of the grid where the fused weight is at least ``min_weight``."""
    mesh = grid.extract_triangle_mesh(weight_threshold=float(min_weight)).cpu()
    if mesh.is_empty() or "colors" not in mesh.vertex:
        return Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                    np.zeros((0, 3), np.uint8), np.zeros((0, 3), np.float32))
    rgb = np.clip(np.rint(mesh.vertex.colors.numpy() * 255.0), 0, 255).astype(np.uint8)
    normals = (mesh.vertex.normals.numpy() if "normals" in mesh.vertex
               else np.zeros_like(mesh.vertex.positions.numpy()))
    return merge_duplicate_vertices(Mesh(
        vertices=mesh.vertex.positions.numpy().astype(np.float32),
        faces=mesh.triangle.indices.numpy().astype(np.int32), rgb=rgb,
        normals=normals.astype(np.float32)))


def merge_duplicate_vertices(mesh: Mesh) -> Mesh:
    """``mesh`` with vertices at exactly the same position made one (the first, its colour and
    normal kept, the order of first occurrences kept) and the faces that collapse dropped.
    open3d's marching cubes can emit a vertex twice where voxel blocks meet (measured: 12 of
    195816 on the synthetic room), which splits the surface there for the connected components
    and makes the file's vertex count differ from what mesh readers that merge (trimesh) see."""
    _, first, inverse = np.unique(mesh.vertices, axis=0, return_index=True, return_inverse=True)
    if len(first) == len(mesh.vertices):
        return mesh
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[inverse.reshape(-1)][mesh.faces].astype(np.int32)
    solid = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    keep = first[order]
    return Mesh(vertices=mesh.vertices[keep], faces=faces[solid], rgb=mesh.rgb[keep],
                normals=mesh.normals[keep])


def component_labels(n_vertices: int, faces: np.ndarray) -> np.ndarray:
    """Connected component of each face ``(F,)`` (faces sharing a vertex are connected)."""
    a = np.concatenate([faces[:, 0], faces[:, 1]])
    b = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n_vertices, n_vertices))
    _, labels = connected_components(graph, directed=False)
    return labels[faces[:, 0]]


def remove_small_components(mesh: Mesh, min_frac: float) -> tuple[Mesh, int]:
    """Drop connected components with fewer than ``min_frac`` of all faces, and the vertices no
    face uses; returns the mesh and the number of components removed."""
    if len(mesh.faces) == 0:
        return mesh, 0
    labels = component_labels(len(mesh.vertices), mesh.faces)
    sizes = np.bincount(labels)
    small = sizes < min_frac * len(mesh.faces)
    faces = mesh.faces[~small[labels]]
    used, inverse = np.unique(faces.reshape(-1), return_inverse=True)
    mesh = Mesh(vertices=mesh.vertices[used], faces=inverse.reshape(-1, 3).astype(np.int32),
                rgb=mesh.rgb[used], normals=mesh.normals[used])
    return mesh, int(np.count_nonzero(small & (sizes > 0)))
