"""The maps stage: dense keyframe depth, multi-view filter, point cloud and TSDF mesh.

:func:`build_maps` takes what tracking produced (:class:`lgu_recon.slam.system.SlamResult`) and the
frames (:class:`lgu_recon.io.frames.Sequence`) and writes, into ``out_dir``:

- ``points.ply``: filtered keyframe depth as world points (xyz, normals, rgb), voxel-downsampled;
- ``mesh.ply``: the TSDF mesh with vertex colours, small floating components removed: of the
  sensor depth of every placed frame for RGB-D input, else of the filtered keyframe depth;
- ``dense/`` when asked: COLMAP's dense workspace with the filtered depth (:mod:`lgu_recon.recon.dense_workspace`);
- ``depth/`` with ``save_depth``: the filtered keyframe depth (0 = rejected) as 16-bit PNG or .npy.

Depth: the 1/8-grid inverse depth is upsampled to the working resolution (joint bilateral with the
image as guide, or the network's convex mask when one is passed); for metric (RGB-D) input with
``depth_source="auto"`` the valid sensor depth pixels replace the estimate.  When no depth survives
the filter the report says why and points and mesh are skipped: the stage never raises for lack of
depth.  (The COLMAP model is :mod:`lgu_recon.recon.sparse_model`'s.)
"""

from __future__ import annotations

import collections.abc
import logging
import time
from pathlib import Path

import numpy as np
import torch

from lgu_recon.config.options import MapsOptions, SensorOptions
from lgu_recon.geometry import se3
from lgu_recon.io import colmap
from lgu_recon.io.sensor_depth import depth_edges
from lgu_recon.io.ply import write_mesh, write_point_cloud
from lgu_recon.recon import depth as dense_depth
from lgu_recon.ops import depth_filter_ext
from lgu_recon.ops.depth_filter import NEIGHBOURS, consistency_mask
from lgu_recon.recon.dense_workspace import DenseTarget, write_dense_workspace
from lgu_recon.recon.pointcloud import keyframe_points, voxel_downsample
from lgu_recon.recon.tsdf import (
    BLOCK_RESOLUTION,
    TOUCH_STRIDE,
    extract_mesh,
    fit_memory,
    fusable,
    integrate,
    open3d_device,
    remove_small_components,
    tsdf_parameters,
)

Tensor = torch.Tensor

DEPTH_DIR = "depth"


def points_file(segment: int) -> str:
    """``points.ply`` for segment 0, ``points_N.ply`` for segment N."""
    return "points.ply" if segment == 0 else f"points_{segment}.ply"


def mesh_file(segment: int) -> str:
    """``mesh.ply`` for segment 0, ``mesh_N.ply`` for segment N."""
    return "mesh.ply" if segment == 0 else f"mesh_{segment}.ply"



def dense_disparity(result, seq, options: MapsOptions, device: torch.device,
                    upsample_masks: Tensor | None = None) -> tuple[Tensor, str, bool]:
    """Keyframe inverse depth ``(K, H, W)`` at the working resolution (0 = invalid), a
    description of where it came from, and whether the sensor's depth is in it."""
    disps = result.keyframe_disps.to(device=device, dtype=torch.float32)
    if upsample_masks is not None:
        masks = upsample_masks.to(device, torch.float32)
        up, how = dense_depth.convex_upsample(disps, masks), "convex mask"
    elif options.upsample == "bilateral":
        images = torch.from_numpy(np.stack([seq[int(k)].image for k in result.keyframes]))
        guide = images.to(device).permute(0, 3, 1, 2).float() / 255.0
        up, how = dense_depth.joint_bilateral_upsample(disps, guide, result.grid), "joint bilateral"
    else:
        up, how = dense_depth.bilinear_upsample(disps, result.grid), "bilinear"
    if options.edge_ratio is not None:
        up = torch.where(dense_depth.smooth_mask(disps, options.edge_ratio, result.grid), up, torch.zeros_like(up))
        how += f", discontinuities > {options.edge_ratio:g} dropped"
    if seq.valid is not None:
        up = up * torch.from_numpy(seq.valid).to(up)
        how += ", undistortion border dropped"
    sensor = [seq[int(k)].depth for k in result.keyframes]
    if options.depth_source == "auto" and result.metric and any(d is not None for d in sensor):
        blank = np.zeros(up.shape[1:], np.float32)
        depth = np.stack([blank if d is None else d.astype(np.float32) for d in sensor])
        merged = dense_depth.merge_sensor_depth(up, torch.from_numpy(depth).to(device))
        return merged, f"sensor depth, estimate ({how}) in its holes", True
    return up, f"estimate ({how})", False


def _voxel_from_px(px: float, depth_values: np.ndarray, fx: float) -> float:
    return px * float(np.median(depth_values)) / fx


def build_maps(result, seq, options: MapsOptions, out_dir: Path, log: logging.Logger,
               upsample_masks: Tensor | None = None, dense: DenseTarget | None = None,
               sensor: SensorOptions = SensorOptions()) -> dict:
    """Write the maps of one tracked segment into ``out_dir`` (named by ``result.segment``:
    :func:`points_file`, :func:`mesh_file`, :func:`model_dir`); returns the report section.

    Args:
        result: a ``SlamResult`` (``poses_c2w (N, 7)``, ``keyframes (K,)``,
            ``keyframe_poses_c2w (K, 7)``, ``keyframe_disps (K, h, w)``, ``metric``).
        seq: the ``Sequence`` that was tracked (working images, intrinsics, image paths, sensor
            depth).
        options: :class:`MapsOptions` (``options.enabled`` is the caller's to check).
        out_dir: the output folder (exists).
        log: logger for progress and warnings.
        upsample_masks: ``(K, 576, h, w)`` convex-upsampling logits of a learned matcher, or None.
        dense: where to build COLMAP's dense workspace with the filtered depth
            (:mod:`lgu_recon.recon.dense_workspace`), or None.
        sensor: the depth camera's noise model (RGB-D: the TSDF's voxel, truncation and range).
    """
    options.check()
    out_dir = Path(out_dir)
    device = torch.device(options.device)
    timings: dict[str, float] = {}
    report: dict = {"message": None, "notes": [], "timings_s": timings}
    intr = torch.as_tensor(np.asarray(seq.intrinsics), dtype=torch.float32, device=device)
    fx = float(seq.intrinsics[0])
    kf_c2w = torch.as_tensor(result.keyframe_poses_c2w, dtype=torch.float64, device=device)
    kf_w2c = se3.inv(kf_c2w)

    t = time.perf_counter()
    disps, source, with_sensor = dense_disparity(result, seq, options, device, upsample_masks)
    _sync(device)
    timings["depth"] = time.perf_counter() - t

    t = time.perf_counter()
    offsets = NEIGHBOURS[options.filter_neighbours]
    counts = depth_filter_ext.depth_filter(kf_w2c, disps, intr, offsets, options.filter_thresh)
    keep = consistency_mask(disps, counts, options.filter_count, options.filter_frac)
    depth = dense_depth.disp_to_depth(disps)
    filtered = torch.where(keep, depth, torch.zeros_like(depth))
    _sync(device)
    timings["filter"] = time.perf_counter() - t
    valid_values = filtered[keep].cpu().numpy()
    report["depth"] = {
        "source": source, "keyframes": len(result.keyframes),
        "valid_fraction": round(float((disps > 0).float().mean()), 4),
        "kept_fraction": round(float(keep.float().mean()), 4),
        "median_depth": float(np.median(valid_values)) if valid_values.size else None,
    }
    report["filter"] = {"neighbours": options.filter_neighbours, "offsets": list(offsets),
                        "thresh": options.filter_thresh, "min_count": options.filter_count,
                        "mean_frac": options.filter_frac}
    log.info("maps: %d keyframes, depth from %s, %.1f%% of pixels kept by the filter",
             len(result.keyframes), source, 100 * report["depth"]["kept_fraction"])

    images = [seq[int(k)].image for k in result.keyframes]
    names_all = colmap.workspace_image_names(list(seq.image_paths))
    kf_names = [names_all[int(k)] for k in result.keyframes]
    if options.save_depth:
        t = time.perf_counter()
        stems = [Path(n).stem for n in kf_names]
        report["depth_maps"] = {"folder": DEPTH_DIR, **dense_depth.save_depth_maps(
            out_dir / DEPTH_DIR, stems, filtered.cpu().numpy(), options.save_depth,
            bool(result.metric))}
        timings["depth_export"] = time.perf_counter() - t

    if dense is not None:
        t = time.perf_counter()
        report["dense"] = write_dense_workspace(dense, np.asarray(result.keyframes),
                                                filtered.cpu().numpy(), np.asarray(seq.intrinsics))
        timings["dense"] = time.perf_counter() - t

    cloud = None
    if not valid_values.size:
        reason = _no_depth_reason(result, disps, counts, options)
        report["message"] = (f"no depth survived the multi-view filter ({reason}); "
                             f"{points_file(result.segment)} and {mesh_file(result.segment)} were not written")
        log.warning("maps: %s", report["message"])
        report["points"] = {"skipped": reason}
        report["mesh"] = {"skipped": reason}
    else:
        t = time.perf_counter()
        pts = keyframe_points(filtered, keep, kf_c2w, torch.from_numpy(np.stack(images)).to(device),
                              intr)
        voxel = (options.points_voxel if options.points_voxel is not None
                 else _voxel_from_px(options.points_voxel_px, valid_values, fx))
        cloud = voxel_downsample(pts, voxel, device)
        if options.points:
            write_point_cloud(out_dir / points_file(result.segment), cloud.xyz.astype(np.float32), cloud.rgb,
                              cloud.normals)
        report["points"] = {"file": points_file(result.segment) if options.points else None,
                            "count": len(cloud), "from_pixels": len(pts), "voxel": voxel}
        timings["points"] = time.perf_counter() - t
        if options.mesh:
            t = time.perf_counter()
            report["mesh"] = _mesh(filtered.cpu().numpy(), kf_w2c, seq, result, valid_values,
                                   with_sensor, options, sensor, out_dir, report["notes"])
            timings["mesh"] = time.perf_counter() - t
            if "skipped" in report["mesh"]:
                log.warning("maps: mesh skipped: %s", report["mesh"]["skipped"])

    for key in timings:
        timings[key] = round(timings[key], 3)
    log.info("maps: %s points, %s mesh triangles (%s)",
             report.get("points", {}).get("count", 0), report.get("mesh", {}).get("triangles", 0),
             ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()))
    return report


def _sync(device: torch.device) -> None:
    """Wait for queued GPU work, so stage timings are the stage's own."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _no_depth_reason(result, disps: Tensor, counts: Tensor, options: MapsOptions) -> str:
    """Why nothing passed the filter, in words."""
    if not bool((disps > 0).any()):
        return "the keyframes have no valid inverse depth"
    if len(result.keyframes) < 2:
        return "a single keyframe has no neighbour to confirm its depth"
    if not bool((counts >= options.filter_count).any()):
        return (f"no pixel agrees with {options.filter_count} neighbour keyframes within "
                f"{options.filter_thresh:g} relative depth (maps.filter_thresh / filter_count)")
    return f"every consistent pixel is beyond 1/{options.filter_frac:g} of the mean depth"


class EdgeFreeDepths(collections.abc.Sequence):
    """The sensor depth of frames ``frames`` of ``seq`` without its flying pixels
    (:func:`~lgu_recon.io.sensor_depth.depth_edges`), made as each map is read from the edges
    found once and kept as bits: the fusion reads the maps several times, and copies of a long
    recording's depth would double the memory it takes."""

    def __init__(self, seq, frames: list[int], sensor: SensorOptions):
        self.seq, self.frames = seq, frames
        self.edges, self.dropped = [], 0
        for i in frames:  # packed one at a time: a long recording's masks would not fit unpacked
            edges = depth_edges(seq[int(i)].depth, sensor)
            self.dropped += int(edges.sum())
            self.edges.append(np.packbits(edges))

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, k: int) -> np.ndarray:
        depth = self.seq[int(self.frames[k])].depth
        edges = np.unpackbits(self.edges[k], count=depth.size).reshape(depth.shape).astype(bool)
        return np.where(edges, np.zeros_like(depth), depth)


def fusion_frames(result, seq, filtered: np.ndarray, kf_w2c: Tensor, options: MapsOptions,
                  sensor: SensorOptions):
    """What the TSDF fuses: ``(depths, images, w2c (K, 4, 4), description, whether the maps are
    sensor depth, edge pixels dropped)``.  The sensor depth of every placed frame without its flying pixels
    (:class:`EdgeFreeDepths`) where ``tsdf_frames`` asks for it (``auto``:
    wherever the run is metric and has sensor depth), each frame's noisy map averaging the
    others' in the TSDF; else the keyframes' filtered depth (the filter rejects flying pixels)."""
    placed = result.placed & np.isfinite(result.poses_c2w).all(axis=1)
    frames = np.flatnonzero(placed & seq.depth_frames).tolist()
    if options.tsdf_frames != "keyframes" and result.metric and frames:
        poses = torch.as_tensor(result.poses_c2w[frames], dtype=torch.float64)
        w2c = se3.to_matrix(se3.inv(poses)).numpy()
        depths = EdgeFreeDepths(seq, frames, sensor)
        return (depths, seq.images(frames), w2c,
                f"sensor depth of {len(frames)} placed frames", True, depths.dropped)
    return (filtered, seq.images(result.keyframes), se3.to_matrix(kf_w2c).cpu().numpy(),
            f"filtered depth of {len(filtered)} keyframes", False, 0)


def _mesh(filtered: np.ndarray, kf_w2c: Tensor, seq, result, valid_values: np.ndarray,
          with_sensor: bool, options: MapsOptions, sensor: SensorOptions, out_dir: Path,
          notes: list) -> dict:
    """TSDF fusion (:func:`fusion_frames`) and ``mesh.ply``; the report's mesh section: the grid's
    parameters and the rules that chose them, the maps fused and the fraction of their pixels
    whose depth went into the TSDF, and the mesh's vertices, triangles, ``area`` (in the scene's
    units squared: m^2 when metric) and ``extent`` (its bounding box's sides).  The sensor's noise
    model sets the grid wherever the depth is the sensor's (:func:`~lgu_recon.recon.tsdf.tsdf_parameters`)."""
    o3d_device, note = open3d_device(options.device)
    if note:
        notes.append(note)
    depths, images, w2c, what, all_frames, edges = fusion_frames(result, seq, filtered, kf_w2c,
                                                                 options, sensor)
    if options.tsdf_frames == "all" and not all_frames:
        notes.append("maps.tsdf_frames all needs metric sensor depth; the keyframes were fused")
    from_sensor = all_frames or with_sensor
    if all_frames:
        valid_values = np.concatenate([d[::TOUCH_STRIDE, ::TOUCH_STRIDE].reshape(-1) for d in depths])
        valid_values = valid_values[valid_values > 0]
    params = tsdf_parameters(valid_values, float(seq.intrinsics[0]), bool(result.metric), options,
                             sensor if from_sensor else None)
    params, blocks = fit_memory(depths, np.asarray(seq.intrinsics), w2c, params, options, o3d_device)
    grid = integrate(depths, images, np.asarray(seq.intrinsics), w2c, params,
                     BLOCK_RESOLUTION, int(blocks * 1.2) + 16, o3d_device)
    mesh, removed = remove_small_components(extract_mesh(grid, options.tsdf_min_weight),
                                            options.mesh_min_component_frac)
    used = fusable(depths, params.depth_max)
    fused = valid = pixels = 0
    for depth, use in zip(depths, used):
        valid += int((depth > 0).sum())
        fused += int(((depth > 0) & (depth <= params.depth_max)).sum()) if use else 0
        pixels += depth.size
    section = {"depth": what, "voxel": params.voxel, "trunc": params.trunc,
               "depth_max": params.depth_max, "voxel_rule": params.rule,
               "depth_max_rule": params.depth_rule, "blocks": blocks, "device": str(o3d_device),
               "components_removed": removed, "maps_fused": int(used.sum()),
               "edges_dropped": round(edges / pixels, 4), "fused_fraction": round(fused / pixels, 4),
               "fused_of_valid": round(fused / max(valid, 1), 4)}
    if len(mesh.faces) == 0:
        return {**section, "skipped": f"the TSDF holds no surface with weight >= "
                f"{options.tsdf_min_weight:g} (maps.tsdf_min_weight)"}
    write_mesh(out_dir / mesh_file(result.segment), mesh.vertices, mesh.faces, mesh.rgb, mesh.normals)
    corners = mesh.vertices[mesh.faces].astype(np.float64)  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    extent = mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)
    return {**section, "file": mesh_file(result.segment), "vertices": len(mesh.vertices),
            "triangles": len(mesh.faces), "area": round(float(area.sum()), 4),
            "extent": [round(float(e), 4) for e in extent]}
