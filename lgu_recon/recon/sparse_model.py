"""The sparse model: measured tracks triangulated with the SLAM's poses, then refined by pycolmap.

COLMAP does this part well, so pycolmap does it: each track is triangulated robustly
(``estimate_triangulation``, LO-RANSAC on the reprojection error), the observations RANSAC rejects
are dropped, and Ceres bundle adjustment (``create_pose_prior_bundle_adjuster``, Cauchy loss)
refines the points and the poses, the intrinsics held fixed unless asked.  Observations whose error stays
above ``max_error`` and points seen under less than ``min_angle`` are filtered as COLMAP's mapper
does, and the adjustment runs again on what is left.

The SLAM's camera centres enter the adjustment as position priors (pycolmap's pose-prior
adjuster), with a standard deviation of ``prior_steps`` times the median distance between
consecutive frames.  They fix the gauge in the SLAM's world frame and scale (metric for RGB-D),
where the keyframes' depth maps live, and they keep the scale from drifting: without them the
adjustment of measured tracks alone shrank KITTI 07's first 160 frames by 11 % from end to end
(forward motion constrains the scale weakly) and raised the ATE from 0.315 m to 0.42 m, while with
priors of 0.03 to 0.3 steps it stayed at or under the SLAM's (0.307-0.315 m; 0.1 steps: 0.307 m)
and fell on Strecha's fountain from 4.6 mm to 3.2 mm (measured with the frame-to-frame tracks of
an earlier version, at the input resolution; with the anchored tracks of
:mod:`lgu_recon.recon.tracks` and 0.1 steps: 0.292 m and 2.4 mm).  The priors hold the positions
only; the orientations are free.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lgu_recon.config.options import SparseOptions
from lgu_recon.eval.colmap import observation_errors
from lgu_recon.geometry import se3
from lgu_recon.io import colmap
from lgu_recon.io.atomic import write_bytes_atomic
from lgu_recon.io.export import ExportView, export_images, export_view, to_working_intrinsics
from lgu_recon.recon.tracks import DepthPrior, depth_priors, measure_tracks

IMAGES_DIR = "images"
"""The export images, shared by every segment's model as COLMAP's own models share theirs."""


def model_dir(segment: int) -> str:
    """``sparse/N``: segment N's COLMAP model."""
    return f"sparse/{segment}"


def registered_frames(result, images: str) -> np.ndarray:
    """The frames a segment's model registers: its keyframes (``images="keyframes"``) or all its
    placed frames (``"all"``)."""
    if images == "keyframes":
        return np.asarray(result.keyframes, dtype=np.int64)
    return np.flatnonzero(result.placed)


@dataclass
class SparseModel:
    """The refined model and what it says about the frames.

    ``reconstruction``: the ``pycolmap.Reconstruction`` (image ``m + 1`` is registered frame ``m``);
    ``poses_c2w``: ``(N, 7)`` refined poses of the registered frames, in the SLAM's world frame;
    ``intrinsics``: ``(4,)`` the model's camera (refined where the focal is), in
    lgu-recon's pixel convention; ``dist``: its radial distortion where the model estimated one,
    OpenCV order ``(k1, k2, p1, p2)`` (``()``: a pinhole); ``stats``: counts and errors for the
    report (:func:`model_report`); ``view``: the export images, with the model's camera;
    ``working_intrinsics``: the model's camera for the working images.
    """

    reconstruction: object
    poses_c2w: np.ndarray
    intrinsics: np.ndarray
    stats: dict
    dist: tuple[float, ...] = ()
    view: ExportView | None = None
    working_intrinsics: np.ndarray | None = None


def triangulate(obs: colmap.Observations, poses_w2c: np.ndarray, camera,
                options: SparseOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust triangulation of every track.

    Args:
        obs: observations (``point`` is the track, ``image`` the registered frame, ``uv`` in
            lgu-recon pixels).
        poses_w2c: ``(N, 7)`` world-to-camera poses of the registered frames.
        camera: the ``pycolmap.Camera`` of every frame.
    Returns:
        ``xyz (P, 3)``, ``ok (P,) bool`` (a point was found), ``inlier (M,) bool`` per observation.
    """
    import pycolmap

    rigid = [pycolmap.Rigid3d(pycolmap.Rotation3d(p[3:]), p[:3]) for p in poses_w2c]
    opts = pycolmap.EstimateTriangulationOptions()
    opts.min_tri_angle = math.radians(options.min_angle)
    opts.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    opts.ransac.max_error = options.max_error
    opts.ransac.random_seed = options.seed
    n_points = int(obs.point.max()) + 1 if len(obs) else 0
    order = np.argsort(obs.point, kind="stable")
    bounds = np.searchsorted(obs.point[order], np.arange(n_points + 1))
    xyz, ok = np.zeros((n_points, 3)), np.zeros(n_points, bool)
    inlier = np.zeros(len(obs), bool)
    uv = obs.uv + colmap.COLMAP_PIXEL_OFFSET
    for p in range(n_points):
        rows = order[bounds[p]:bounds[p + 1]]
        found = pycolmap.estimate_triangulation(uv[rows], [rigid[i] for i in obs.image[rows]],
                                                [camera] * len(rows), opts)
        if found is None:
            continue
        mask = np.asarray(found["inliers"], bool)
        if mask.sum() < 2:
            continue
        xyz[p], ok[p] = np.asarray(found["xyz"]).reshape(3), True
        inlier[rows[mask]] = True
    return xyz, ok, inlier


def position_priors(rec, poses_c2w: np.ndarray, sigma: float) -> list:
    """One ``pycolmap.PosePrior`` per image ``m + 1`` of ``rec``: the camera centre of
    ``poses_c2w[m]`` with an isotropic standard deviation ``sigma``."""
    import pycolmap

    priors = []
    for m, pose in enumerate(poses_c2w):
        prior = pycolmap.PosePrior()
        prior.corr_data_id = rec.images[m + 1].data_id
        prior.position = np.asarray(pose[:3], np.float64)
        prior.position_covariance = np.eye(3) * sigma**2
        prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        priors.append(prior)
    return priors


def bundle_adjust(rec, priors: list, options: SparseOptions, refine_focal: bool = False) -> dict:
    """Ceres BA (in place) over every registered image's pose and every point of ``rec``, with
    the camera centres pulled to ``priors`` (which also fix the gauge); the intrinsics held fixed
    unless ``refine_focal`` (then the focal lengths are refined, one for both
    axes where the camera is SIMPLE_PINHOLE; the principal point stays, as COLMAP's mapper keeps it
    by default: it is barely observable from tracks).
    Returns the solver's summary (costs, iterations, seconds)."""
    import pycolmap

    refine_intrinsics = refine_focal
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.refine_focal_length = refine_intrinsics
    opts.refine_principal_point = False
    opts.refine_extra_params = refine_intrinsics
    opts.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    opts.ceres.loss_function_scale = options.loss_scale
    opts.ceres.solver_options.max_num_iterations = options.max_iterations
    opts.ceres.solver_options.function_tolerance = (options.intrinsics_tolerance if refine_intrinsics
                                                    else options.function_tolerance)
    opts.ceres.solver_options.num_threads = torch.get_num_threads()
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    if not refine_intrinsics:
        for camera_id in rec.cameras:
            config.set_constant_cam_intrinsics(camera_id)
    adjuster = pycolmap.create_pose_prior_bundle_adjuster(
        opts, pycolmap.PosePriorBundleAdjustmentOptions(), config, priors, rec)
    ceres = adjuster.solve().ceres_summary
    return {"initial_cost": round(float(ceres.initial_cost), 3),
            "final_cost": round(float(ceres.final_cost), 3),
            "iterations": int(ceres.num_successful_steps + ceres.num_unsuccessful_steps),
            "seconds": round(float(ceres.total_time_in_seconds), 3)}


def image_poses_c2w(rec, n_images: int) -> np.ndarray:
    """``(N, 7)`` camera-to-world poses of images ``1 .. N`` of ``rec``."""
    w2c = np.zeros((n_images, 7))
    for m in range(n_images):
        pose = rec.images[m + 1].cam_from_world()
        w2c[m, :3] = np.asarray(pose.translation)
        w2c[m, 3:] = np.asarray(pose.rotation.quat)
    return se3.inv(torch.as_tensor(w2c)).numpy()


def prior_sigma(poses_c2w: np.ndarray, fraction: float) -> float:
    """``fraction`` of the median distance between consecutive camera centres ``(N, 7)``."""
    steps = np.linalg.norm(np.diff(np.asarray(poses_c2w)[:, :3], axis=0), axis=1)
    return fraction * max(float(np.median(steps)) if len(steps) else 0.0, 1e-9)


def refine(obs: colmap.Observations, rgb: np.ndarray, poses_c2w: np.ndarray,
           intrinsics: np.ndarray, size: tuple[int, int], names: list[str],
           options: SparseOptions, refine_focal: bool = False, lens: str = "none",
           depth: bool = False) -> SparseModel:
    """Triangulate the tracks ``obs`` (colours ``rgb (M, 3) uint8``) with ``poses_c2w (N, 7)``,
    then, with ``options.refine``, bundle-adjust poses and points twice (outliers filtered after
    each), the SLAM's camera centres as priors (:func:`position_priors`, standard deviation
    :func:`prior_sigma` of ``options.prior_steps``, or of ``prior_steps_depth`` where the tracking
    had sensor depth, ``depth``, and the focal is not refined: tracked through a wrong focal, the
    depth does not place the centres to millimetres); else only filter the triangulated points.  Where the focal lengths are
    refined (``refine_focal``) and ``intrinsics`` has square pixels (fx = fy), one focal length is
    refined (:func:`colmap.single_focal`), and with it the radial distortion ``lens`` (a key of
    :data:`colmap.LENS_MODELS`; the images are taken to be distorted by it, the tracks measured in
    them; the tracks are triangulated with a pinhole, so the observations that a strong lens
    moves by more than ``max_error`` are rejected: the pipeline then tracks again on images
    undistorted with the model's estimate).

    ``intrinsics (4,)`` and ``size (H, W)`` are those of the images the tracks were measured in;
    ``names`` the images' file names.
    """
    import pycolmap

    poses_c2w = np.asarray(poses_c2w, np.float64)
    w2c = se3.inv(torch.as_tensor(poses_c2w)).numpy()
    camera = colmap.pinhole_camera(intrinsics, size)
    xyz, ok, inlier = triangulate(obs, w2c, camera, options)
    inlier &= ok[obs.point]
    kept = obs.select(inlier)
    xyz = xyz[np.unique(obs.point[inlier])]
    colours = point_colours(kept, rgb[inlier], len(xyz))
    rec = colmap.build_reconstruction(intrinsics, size, names, poses_c2w, xyz, colours, kept)
    stats: dict = {"tracks": int(ok.size), "triangulated": int(len(xyz)),
                   "rejected_by_ransac": int((~inlier).sum())}
    intrinsics_refined = False
    if options.refine and rec.num_points3D() == 0:
        stats["bundle_adjustment"] = {"skipped": "no track could be triangulated"}
    elif options.refine:
        tight = depth and not refine_focal  # the depth placed them, through the right camera
        sigma = prior_sigma(poses_c2w, options.prior_steps_depth if tight else options.prior_steps)
        priors = position_priors(rec, poses_c2w, sigma)
        passes = []
        square = math.isclose(intrinsics[0], intrinsics[1], rel_tol=1e-9)
        lens = lens if refine_focal and square else "none"
        with colmap.single_focal(rec.cameras[1], lens) if square else contextlib.nullcontext():
            for _ in range(2):
                passes.append(bundle_adjust(rec, priors, options, refine_focal))
                passes[-1]["filtered_observations"] = int(pycolmap.ObservationManager(
                    rec).filter_all_points3D(options.max_error, options.min_angle))
        stats["bundle_adjustment"] = {"prior_sigma": sigma, "passes": passes}
        intrinsics_refined = refine_focal
    else:
        stats["filtered_observations"] = int(pycolmap.ObservationManager(rec).filter_all_points3D(
            options.max_error, options.min_angle))
    rec.update_point_3d_errors()
    refined = image_poses_c2w(rec, len(names))
    stats["pose_change"] = {
        "max_translation": float(np.linalg.norm(refined[:, :3] - poses_c2w[:, :3], axis=1).max()),
        "median_translation": float(np.median(np.linalg.norm(refined[:, :3] - poses_c2w[:, :3], axis=1)))}
    camera = colmap.camera_intrinsics(rec.cameras[1])
    dist = colmap.camera_distortion(rec.cameras[1])
    stats["intrinsics"] = {"mode": "refine" if refine_focal else "fixed", "refined": intrinsics_refined,
                           "model": rec.cameras[1].model.name,
                           **dict(zip(("fx", "fy", "cx", "cy"), map(float, camera))),
                           "focal_change": float(camera[0] / intrinsics[0] - 1.0),
                           "distortion": dict(zip(("k1", "k2"), dist[:2])) if dist else None}
    return SparseModel(rec, refined, camera, stats, dist)


def point_colours(obs: colmap.Observations, rgb: np.ndarray, n_points: int) -> np.ndarray:
    """``(P, 3) uint8``: each point's mean colour over its observations' ``rgb (M, 3)``."""
    total = np.zeros((n_points, 3))
    np.add.at(total, obs.point, rgb.astype(np.float64))
    count = np.bincount(obs.point, minlength=n_points)[:, None]
    return np.rint(total / np.maximum(count, 1)).astype(np.uint8)


def build_sparse(result, seq, frames: np.ndarray, names: list[str], options: SparseOptions,
                 images_dir: Path | None, progress=None, refine_focal: bool = False,
                 lens: str = "none") -> SparseModel:
    """The sparse model of one tracked segment: export images (written to ``images_dir`` as they
    are read, unless None), tracks measured in them, triangulated and refined (:func:`refine`).

    Args:
        result: the segment's ``SlamResult`` (``poses_c2w``, ``keyframes``,
            ``keyframe_poses_c2w``, ``keyframe_disps`` on ``grid``).
        seq: the tracked ``Sequence``; frames: ``(N,)`` the registered frames' indices in it,
            in order; names: their image file names.
        progress: ``progress(done, N)`` per frame tracked, or None.
        refine_focal: the adjustment refines the focal too (:func:`refine`), and ``lens``'s
            radial distortion.
    """
    import pycolmap

    # COLMAP's process-wide generator (some of its estimators draw from it, not from the seed
    # their options carry): set here, a model does not depend on what the process ran before it
    # (earlier sequences of a batch, earlier tests); 0 gives what a fresh process gives
    pycolmap.set_random_seed(options.seed)
    view = export_view(seq, options.export_size)
    poses = np.asarray(result.poses_c2w, np.float64)[frames]
    reference = colmap.nearest_keyframe(len(seq), np.asarray(result.keyframes))[frames]
    prior = depth_priors(torch.as_tensor(np.asarray(result.keyframe_poses_c2w), dtype=torch.float64),
                         result.keyframe_disps, result.grid,
                         torch.as_tensor(np.asarray(seq.intrinsics), dtype=torch.float64),
                         torch.as_tensor(poses), torch.as_tensor(reference)).numpy()
    working = np.asarray(seq.intrinsics, np.float64)
    scale = np.asarray(view.intrinsics[:2]) / working[:2]
    # grid pixel u is working pixel stride u + offset, and export pixels are an affine map of those
    origin = (result.grid.offset - working[2:]) * scale + np.asarray(view.intrinsics[2:])
    lattice = DepthPrior(prior, origin, result.grid.stride * scale)

    def images():
        for name, image in zip(names, export_images(seq, frames, view)):
            if images_dir is not None:
                write_bytes_atomic(images_dir / name, colmap.encode_image(image, name))
            yield image

    if images_dir is not None:
        images_dir.mkdir(parents=True, exist_ok=True)
    obs, rgb = measure_tracks(images(), poses, view.intrinsics, lattice, options.tracks,
                              view.valid, progress)
    model = refine(obs, rgb, poses, view.intrinsics, view.size, names, options, refine_focal, lens,
                   depth=result.metric)
    model.view = dataclasses.replace(view, intrinsics=model.intrinsics)
    model.working_intrinsics = to_working_intrinsics(view, working, model.intrinsics)
    return model


MIN_OBSERVATIONS = 50
"""An image with fewer measured observations is named in a warning: its pose rests on too little."""

MAX_MEAN_ERROR_PX = 2.0
"""An image whose observations' mean reprojection error is above this is named in a warning."""


def model_report(model: SparseModel) -> tuple[dict, list[str]]:
    """report.json's ``sparse`` section of ``model`` and the warnings it calls for (images with
    under :data:`MIN_OBSERVATIONS` observations or a mean error above :data:`MAX_MEAN_ERROR_PX`)."""
    rec = model.reconstruction
    errors = observation_errors(rec)
    per_image = []
    for image_id in sorted(errors):
        e = errors[image_id]
        per_image.append({"image": rec.images[image_id].name, "observations": int(len(e)),
                          "mean_error_px": round(float(e.mean()), 4) if len(e) else None})
    all_errors = np.concatenate(list(errors.values())) if errors else np.zeros(0)
    lengths = np.array([p.track.length() for p in rec.points3D.values()])
    view = model.view
    section = {
        "images": len(per_image),
        "points3D": int(rec.num_points3D()),
        "observations": int(len(all_errors)),
        "mean_reprojection_error_px": round(float(all_errors.mean()), 4) if len(all_errors) else None,
        "median_reprojection_error_px": round(float(np.median(all_errors)), 4) if len(all_errors) else None,
        "mean_observations_per_image": round(len(all_errors) / max(len(per_image), 1), 1),
        "min_observations_per_image": min((p["observations"] for p in per_image), default=0),
        "mean_track_length": round(float(lengths.mean()), 3) if len(lengths) else 0.0,
        "max_track_length": int(lengths.max()) if len(lengths) else 0,
        "image_size": None if view is None else {"height": view.size[0], "width": view.size[1]},
        **model.stats,
        "per_image": per_image,
    }
    warnings = []
    few = [p["image"] for p in per_image if p["observations"] < MIN_OBSERVATIONS]
    bad = [p["image"] for p in per_image if p["mean_error_px"] is not None
           and p["mean_error_px"] > MAX_MEAN_ERROR_PX]
    if few:
        warnings.append(f"sparse model: {len(few)} images have under {MIN_OBSERVATIONS} measured "
                        f"observations, their poses rest on little: {_names(few)}")
    if bad:
        warnings.append(f"sparse model: {len(bad)} images have a mean reprojection error above "
                        f"{MAX_MEAN_ERROR_PX:g} px: {_names(bad)}")
    camera = model.stats.get("intrinsics", {})
    if camera.get("mode") == "refine" and not camera["refined"]:
        warnings.append("sparse model: the focal length was not refined (no bundle adjustment ran: "
                        "--no-refine, or no track was triangulated); the model keeps the camera it was "
                        "given (the calibration, or the focal that tracking estimated)")
    return section, warnings


def _names(names: list[str], shown: int = 10) -> str:
    return ", ".join(names[:shown]) + (f" and {len(names) - shown} more" if len(names) > shown else "")
