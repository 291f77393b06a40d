"""``OUT/dense/``: COLMAP's dense workspace, with the keyframes' filtered depth in it.

Laid out as ``colmap image_undistorter`` leaves it, because pycolmap's undistorter writes it from
``sparse/0`` and ``images/``: ``dense/images/`` (hard links to ``images/``; the export images are
undistorted already), ``dense/sparse/`` (the model files directly), ``dense/stereo/`` with
``depth_maps/``, ``normal_maps/``, ``consistency_graphs/``, ``patch-match.cfg`` and
``fusion.cfg``; where the model carries an estimated radial distortion (SIMPLE_RADIAL, RADIAL) the
undistorter writes undistorted images and a PINHOLE camera of its choosing, which the maps follow.
The keyframes' filtered depth and its normals (camera frame, facing the camera)
are written as COLMAP's geometric maps (``NAME.geometric.bin``) at the dense images' size, and
``fusion.cfg`` lists the keyframes, so COLMAP's CPU tools continue from our depth::

    colmap stereo_fusion --workspace_path OUT/dense --input_type geometric --output_path fused.ply
    colmap poisson_mesher --input_path fused.ply --output_path mesh.ply

and on a GPU ``colmap patch_match_stereo --workspace_path OUT/dense`` finds its configuration
(``__auto__, 20`` source images per image) and replaces the maps with its own.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from lgu_recon.io.colmap import camera_intrinsics, write_array
from lgu_recon.io.export import ExportView, to_working
from lgu_recon.recon.pointcloud import backproject_camera, depth_normals

DENSE_DIR = "dense"


@dataclass(frozen=True)
class DenseTarget:
    """Where the workspace goes and what it is built from: ``out_dir / DENSE_DIR`` from the model
    folder ``model`` and images folder ``images`` (relative to ``out_dir``); ``names`` maps a
    frame index to its image name."""

    out_dir: Path
    model: str
    images: str
    names: dict[int, str]


@contextmanager
def _quiet_colmap():
    """COLMAP's own log (glog) down to warnings while it works, restored after."""
    import pycolmap

    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.WARNING.value)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def export_depth(depth: np.ndarray, working_intrinsics: np.ndarray, view: ExportView) -> np.ndarray:
    """A working-resolution depth map ``(H, W)`` (0 = invalid) resampled to the export images
    ``view.size``: each export pixel takes the depth of the working pixel its ray falls in
    (nearest, so no depth is blended across an edge)."""
    H, W = view.size
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    uv = to_working(view, working_intrinsics, np.stack([u.ravel(), v.ravel()], axis=1))
    maps = uv.reshape(H, W, 2).astype(np.float32)
    return cv2.remap(depth.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_NEAREST,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def write_dense_workspace(target: DenseTarget, keyframes: np.ndarray, depth: np.ndarray,
                          working_intrinsics: np.ndarray) -> dict:
    """Build ``dense/`` (see the module docstring) with the depth maps of ``keyframes (K,)``
    (frame indices), ``depth (K, H, W)`` float32 at the working resolution (0 = rejected by the
    filter); returns the report's section."""
    import pycolmap

    dense = target.out_dir / DENSE_DIR
    with _quiet_colmap():
        pycolmap.undistort_images(str(dense), str(target.out_dir / target.model),
                                  str(target.out_dir / target.images), output_type="COLMAP",
                                  copy_policy=pycolmap.FileCopyType.hardlink)
    camera = next(iter(pycolmap.Reconstruction(str(dense / "sparse")).cameras.values()))
    view = ExportView((camera.height, camera.width), camera_intrinsics(camera), None, None)
    intrinsics = torch.as_tensor(view.intrinsics)
    names = []
    for k, d in zip(keyframes, depth):
        if int(k) not in target.names:
            continue
        name = target.names[int(k)]
        full = export_depth(d, working_intrinsics, view)
        valid = full > 0
        # float32, as the maps are written: 2.5x faster than float64 at KITTI's 1226x370 (the
        # normals differ by 3e-5)
        points = backproject_camera(torch.from_numpy(full[None]), intrinsics)
        normals = depth_normals(points, torch.from_numpy(valid[None]))[0].numpy()
        normals[~valid] = 0.0
        write_array(dense / "stereo" / "depth_maps" / f"{name}.geometric.bin", full)
        write_array(dense / "stereo" / "normal_maps" / f"{name}.geometric.bin",
                    normals.astype(np.float32))
        names.append(name)
    (dense / "stereo" / "fusion.cfg").write_text("".join(f"{n}\n" for n in names))
    return {"folder": DENSE_DIR, "depth_maps": len(names), "camera": camera.model.name,
            "size": {"height": view.size[0], "width": view.size[1]}}
