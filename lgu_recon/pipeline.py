"""``run(...)``: input -> SLAM -> outputs, written atomically into the output folder.

The run writes into a temporary sibling folder and renames it to ``out`` only when every stage
has finished, so an interrupted or failed run never leaves a half-written ``out`` behind (and
an existing ``out`` is only replaced with ``overwrite``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from . import __version__
from .config import Config
from .config.options import auto_kind
from .errors import InputError, TrackingError
from .eval.plots import plot_tracking, plot_trajectory
from .eval.profile import StageMeter
from .io.calib import Calibration
from .io.frames import Sequence, open_sequence
from .io import colmap
from .io.atomic import write_text_atomic
from .io.export import check_export_size
from .io.sensor_depth import colour_offset, depth_sample, offset_warning, sensor_report
from .io.trajectory import Trajectory, write_tum
from .matchers.base import Matcher
from .matchers.classical import ClassicalMatcher
from .recon.dense_workspace import DenseTarget
from .recon.lens import largest_shift_px, undistort_segment, undistort_sequence
from .recon.maps import build_maps
from .recon.sparse_model import IMAGES_DIR, build_sparse, model_dir, model_report, registered_frames
from .slam.quality import FrameQuality, status_counts
from .slam.system import Slam, SlamResult

LOG = logging.getLogger("lgu_recon")

MATCHERS = ("classical", "droid", "lgu")
"""``classical`` needs no weights; ``droid`` and ``lgu`` need ``--weights FILE``."""


@dataclass
class RunPaths:
    input: Path
    out: Path
    calib: Path | None = None
    depth: Path | None = None


def make_matcher(cfg: Config, kind: str | None = None, depth: bool = False,
                 size: tuple[int, int] | None = None) -> Matcher:
    """The matcher named by ``cfg.matcher.name``; the classical one needs the ``kind`` of its
    input (``video`` | ``photos``), whether it has sensor ``depth`` and its working ``size``
    ``(H, W)``, which settle its ``auto`` settings."""
    if cfg.matcher.name == "classical":
        if kind is None or size is None:
            raise ValueError("the classical matcher is made for a kind and size of input")
        return ClassicalMatcher(cfg.matcher.classical.for_input(kind, depth, size))
    if cfg.matcher.name in ("droid", "lgu"):
        from .matchers.network import load_network_matcher

        return load_network_matcher(cfg.matcher.name, cfg.matcher.weights, options=cfg.matcher.network,
                                    device=cfg.device, dtype=torch.float32)
    raise InputError(f"unknown matcher {cfg.matcher.name!r}: choose one of {', '.join(MATCHERS)}")


class _Progress:
    """One tqdm bar per stage; silent when ``quiet``."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bars: dict[str, tqdm] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if self.quiet:
            return
        bar = self.bars.get(stage)
        if bar is None:
            unit = {"tracking": "frame", "loading": "frame", "filling": "frame",
                    "sparse": "frame"}.get(stage, "step")
            bar = self.bars[stage] = tqdm(total=total, desc=f"{stage:>10}", unit=unit,
                                          file=sys.stderr, leave=True, dynamic_ncols=True)
        bar.total = total
        bar.update(done - bar.n)
        if done >= total:
            bar.close()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


class EventCounter(logging.Handler):
    """Counts the log records that carry an ``event`` (``extra={"event": ...}``): what the SLAM
    and the matchers decided, for report.json."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.counts: dict[str, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        event = getattr(record, "event", None)
        if event:
            self.counts[event] = self.counts.get(event, 0) + 1


@contextmanager
def _file_log(path: Path, quiet: bool):
    """Log to ``path`` (info and up) and stderr (warnings, unless ``quiet``) for the run; yields
    the :class:`EventCounter` of the run."""
    handler = logging.FileHandler(path)
    handler.setLevel(logging.INFO)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(logging.CRITICAL if quiet else logging.WARNING)
    console.setFormatter(logging.Formatter("warning: %(message)s"))
    counter = EventCounter()
    for h in (handler, console, counter):
        LOG.addHandler(h)
    LOG.setLevel(logging.DEBUG)
    try:
        yield counter
    finally:
        for h in (handler, console, counter):
            LOG.removeHandler(h)
        handler.close()


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not overwrite:
        raise InputError(f"output folder {out} exists; pass --overwrite to replace it or choose "
                         "another --out")
    if out.exists() and not out.is_dir():
        raise InputError(f"output path {out} is a file; choose a folder for --out")


def _publish(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` folder to ``out``, replacing an old ``out`` last."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _upsample_masks(matcher: Matcher, res: SlamResult) -> torch.Tensor | None:
    """The matcher's convex-upsampling masks ``(K, 576, h, w)`` of the keyframes, if it has all."""
    masks = [matcher.upsample_mask(int(k)) for k in res.keyframes]
    return None if any(m is None for m in masks) else torch.stack(masks)


def placement_summary(quality: list[FrameQuality]) -> str:
    """One line: how many frames were placed, how, in how many segments, and which were lost."""
    count = status_counts(quality)
    lost = [i for i, q in enumerate(quality) if q.status == "lost"]
    n_segments = len({q.segment for q in quality if q.segment >= 0})
    line = (f"placed {len(quality) - len(lost)} of {len(quality)} frames "
            f"({count['keyframe']} keyframes, {count['filled']} filled, "
            f"{count['registered']} registered by features)")
    if n_segments > 1:
        line += (f" in {n_segments} unconnected segments (trajectory.txt and sparse/0 hold "
                 "segment 0, trajectory_1.txt and sparse/1 the next, ...)")
    if lost:
        shown = ", ".join(map(str, lost[:10])) + (", ..." if len(lost) > 10 else "")
        line += f"; {len(lost)} lost (frames {shown}), left out of every output"
    return line


def segment_entry(res: SlamResult) -> dict:
    """report.json's entry of one segment."""
    frames = np.flatnonzero(res.placed)
    return {"segment": res.segment, "frames": len(frames), "first": int(frames[0]),
            "last": int(frames[-1]), "keyframes": len(res.keyframes),
            "trajectory": trajectory_name(res.segment)}


def trajectory_name(segment: int, stem: str = "trajectory") -> str:
    """``trajectory.txt`` for segment 0, ``trajectory_N.txt`` for segment N."""
    return f"{stem}.txt" if segment == 0 else f"{stem}_{segment}.txt"


def write_outputs(tmp: Path, seq: Sequence, segments: list[SlamResult], cfg: Config) -> None:
    """trajectory.txt, keyframes.txt and trajectory.png (segment 0), trajectory_N.txt and
    keyframes_N.txt for the further segments, and tracking.png (every frame), into ``tmp``."""
    for res in segments:
        placed = res.placed
        traj = Trajectory(seq.timestamps[placed], res.poses_c2w[placed])
        kf = Trajectory(seq.timestamps[res.keyframes], res.keyframe_poses_c2w)
        header = None
        if len(segments) > 1:
            header = (f"segment {res.segment} of {len(segments)} unconnected segments (each in its "
                      f"own world frame): {placed.sum()} of {len(seq)} frames; see report.json")
        write_tum(tmp / trajectory_name(res.segment), traj, header)
        write_tum(tmp / trajectory_name(res.segment, "keyframes"), kf, header)
        if cfg.output.plots and res.segment == 0:
            plot_trajectory(tmp / "trajectory.png", traj, keyframes=kf, title=seq.name)
    if cfg.output.plots:
        quality = segments[0].quality
        plot_tracking(tmp / "tracking.png", [q.status for q in quality], [q.confidence for q in quality],
                      [q.residual for q in quality], title=f"{seq.name}: tracking per frame")


def with_poses(res: SlamResult, frames: np.ndarray, poses_c2w: np.ndarray) -> SlamResult:
    """``res`` with the poses of ``frames (N,)`` (and of the keyframes among them) replaced by
    ``poses_c2w (N, 7)``."""
    poses = np.array(res.poses_c2w, dtype=np.float64)
    poses[frames] = poses_c2w
    position = {int(f): m for m, f in enumerate(frames)}
    keyframe_poses = np.array(res.keyframe_poses_c2w, dtype=np.float64)
    for k, f in enumerate(res.keyframes):
        if int(f) in position:
            keyframe_poses[k] = poses_c2w[position[int(f)]]
    return dataclasses.replace(res, poses_c2w=poses, keyframe_poses_c2w=keyframe_poses)


def segment_camera(seq: Sequence, res: SlamResult) -> Sequence:
    """``seq`` with the focal length that tracking estimated for segment ``res`` (and used for
    its poses and depths); ``seq`` itself where the focal stayed as given."""
    if res.focal is None:
        return seq
    sx, sy = res.focal.scale
    intrinsics = np.asarray(seq.intrinsics, np.float64) * np.array([sx, sy, 1.0, 1.0])
    source = f"estimated by tracking, starting from {seq.calibration.source}"
    return dataclasses.replace(seq, intrinsics=intrinsics,
                               calibration=seq.calibration.with_focal_scale(sx, sy, source))


def calibration_report(given: Sequence, seq: Sequence, res: SlamResult,
                       first_pass: dict | None = None) -> tuple[dict, str | None]:
    """report.json's ``calibration`` section for segment ``res`` of ``seq`` (the sequence tracked:
    ``given``, the sequence as given, or its re-undistorted copy after a ``first_pass``), in pixels
    of the input images, and the warning where the estimate did not converge (logged; the log gets
    a line either way)."""
    c, tracked = given.calibration, seq.calibration
    section = {"estimated": res.focal is not None, "source": c.source,
               "initial": {"fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy}}
    if first_pass is not None:
        section["first_pass"] = {k: v for k, v in first_pass.items() if k != "message"}
    if res.focal is None:
        return section, None
    f = res.focal
    sx, sy = f.scale
    section.update({"estimate": {"fx": tracked.fx * sx, "fy": tracked.fy * sy},
                    "log_std": f.log_std, "relative_std": f.relative_std,
                    "converged": f.converged,
                    "hypotheses": [{**h, "focal": h["focal"] * tracked.fx / f.initial[0]}
                                   for h in f.tried]})
    std = "unknown" if f.log_std is None else f"{100 * section['relative_std']:.2f} %"
    line = (f"focal length estimated by tracking: {tracked.fx * sx:.1f} px (std {std}) from "
            f"{tracked.source}")
    if f.converged:
        LOG.info(line, extra={"event": "focal_estimated"})
        return section, None
    warning = (f"{line}: it did not converge (the motion does not observe it, e.g. the camera "
               "only translates); pass the camera's calibration with --calib")
    LOG.warning(warning, extra={"event": "focal_not_converged"})
    return section, warning


def sparse_stage(res: SlamResult, seq: Sequence, cfg: Config, tmp: Path,
                 progress) -> tuple[SlamResult, Sequence, dict, DenseTarget]:
    """Measure, triangulate and refine one segment's sparse model, write it (``sparse/N``, images
    in ``images/``); returns the segment with the refined poses (unless ``sparse.refine`` is off),
    the sequence with the model's camera (refined where tracking estimated the focal, and
    undistorted with the radial distortion the model estimated beside it, the segment's keyframe
    depth too: :func:`~lgu_recon.recon.lens.undistort_segment`), the report's section, and the
    dense workspace the model can seed."""
    frames = registered_frames(res, cfg.maps.colmap_images)
    names_all = colmap.workspace_image_names(list(seq.image_paths))
    names = [names_all[int(i)] for i in frames]
    estimated = res.focal is not None
    lens = cfg.calibration.distortion if estimated else "none"  # of the images as exported
    model = build_sparse(res, seq, frames, names, cfg.sparse, tmp / IMAGES_DIR,
                         lambda done, total: progress("sparse", done, total),
                         refine_focal=estimated, lens=lens)
    colmap.write_model(model.reconstruction, tmp / model_dir(res.segment), cfg.maps.colmap_format)
    section, warnings = model_report(model)
    for w in warnings:
        LOG.warning(w)
    LOG.info("sparse: %d images, %d points, %d measured observations, mean reprojection error "
             "%s px, mean track length %.2f", section["images"], section["points3D"],
             section["observations"], section["mean_reprojection_error_px"],
             section["mean_track_length"])
    section = {"model": model_dir(res.segment), "images_dir": IMAGES_DIR,
               "format": cfg.maps.colmap_format, "registered": cfg.maps.colmap_images,
               "refined": cfg.sparse.refine, **section, "warnings": warnings}
    if cfg.sparse.refine:
        res = with_poses(res, frames, model.poses_c2w)
    if section["intrinsics"]["refined"]:
        LOG.info("sparse: focal length refined by %+.2f %%: working intrinsics %s",
                 100 * section["intrinsics"]["focal_change"],
                 np.round(model.working_intrinsics, 3).tolist())
        seq = dataclasses.replace(seq, intrinsics=model.working_intrinsics)
    if model.dist:
        LOG.info("sparse: radial distortion estimated (%s): k1 %.5f, k2 %.5f; the working images "
                 "and keyframe depth are undistorted with it for the maps",
                 section["intrinsics"]["model"], *model.dist[:2], extra={"event": "lens_estimated"})
        res, seq = undistort_segment(res, seq, model.dist)
    dense = DenseTarget(tmp, model_dir(res.segment), IMAGES_DIR,
                        {int(f): n for f, n in zip(frames, names)})
    return res, seq, section, dense


def track(source: Path, seq: Sequence, cfg: Config, matcher: Matcher, progress,
          meter: StageMeter) -> list[SlamResult]:
    """Track ``seq``: its segments (:meth:`Slam.run`), the placement logged; raises
    :class:`TrackingError` when under half of the frames were placed."""
    segments = Slam(cfg, matcher, device=cfg.device).run(seq, progress, meter)
    res = segments[0]
    summary = placement_summary(res.quality)
    n_placed = sum(q.status != "lost" for q in res.quality)
    if n_placed * 2 < len(seq):
        raise TrackingError(f"{source}: {summary}; check that consecutive frames "
                            "overlap (a video, or photos taken in order) and are not blank "
                            "or blurred, or pass --calib if the focal length is unknown")
    (LOG.warning if n_placed < len(seq) or len(segments) > 1 else LOG.info)(summary)
    return segments


def model_segments(segments: list[SlamResult], cameras: list[Sequence], cfg: Config, tmp: Path,
                   progress, meter: StageMeter):
    """:func:`sparse_stage` for every segment: ``(segments, cameras, sections, dense)``, the
    segments refined, their cameras, their report sections and segment 0's dense workspace
    (COLMAP's workspace holds one model)."""
    segments, cameras, sections, dense = list(segments), list(cameras), [], None
    with meter.stage("sparse") as sparse:
        for n, segment in enumerate(segments):
            segments[n], cameras[n], section, target = sparse_stage(segment, cameras[n], cfg,
                                                                    tmp, progress)
            sections.append(section)
            sparse.frames += section["images"]
            dense = dense or target
    return segments, cameras, sections, dense


def model_distortion(section: dict) -> tuple[float, ...]:
    """The radial distortion a model section (:func:`sparse_stage`) estimated, OpenCV order
    ``(k1, k2, 0, 0)``; ``()`` for none."""
    lens = section["intrinsics"]["distortion"]
    return (lens["k1"], lens["k2"], 0.0, 0.0) if lens else ()


def retrack_camera(given: Sequence, camera: Sequence, section: dict,
                   options) -> Calibration | None:
    """The camera to track ``given`` again with, or None: where segment 0's model (report
    ``section``; ``camera``: the segment's sequence after it) estimated a radial distortion that
    moves the working image's points by more than ``options.retrack_fraction`` of its
    half-diagonal somewhere, tracking's pinhole was wrong by that much; the input-resolution
    calibration returned has the model's focal and distortion, marked ``estimated`` (to be
    refined again).  Never where the given calibration has a distortion (the images were
    undistorted with it; the model's is what is left, and stays the exported camera's)."""
    dist = () if given.calibration.has_distortion else model_distortion(section)
    half_diagonal = 0.5 * float(np.hypot(*camera.size))
    shift = largest_shift_px(camera.intrinsics, camera.size, dist) if dist else 0.0
    if shift <= options.retrack_fraction * half_diagonal:
        return None
    ratio = float(camera.intrinsics[0] / given.intrinsics[0])
    source = (f"focal and radial distortion estimated by a first pass, starting from "
              f"{given.calibration.source}")
    return dataclasses.replace(given.calibration.with_focal_scale(ratio, ratio, source),
                               dist=tuple(dist), estimated=True)


def first_pass_entry(given: Sequence, res: SlamResult, camera: Sequence, section: dict) -> dict:
    """report.json's ``calibration.first_pass``: what the pass that tracked with a pinhole found,
    in input pixels, and the line that says why the images are tracked again."""
    focal = given.calibration.fx * float(camera.intrinsics[0] / given.intrinsics[0])
    tracking = None if res.focal is None else given.calibration.fx * res.focal.scale[0]
    dist = model_distortion(section)
    shift = largest_shift_px(camera.intrinsics, camera.size, dist)
    k1, k2 = dist[:2]
    share = shift / (0.5 * float(np.hypot(*camera.size)))
    message = (f"the sparse model found radial distortion (k1 {k1:.4f}, k2 {k2:.4f}) that moves "
               f"image points by up to {shift:.1f} working px ({100 * share:.1f} % of the "
               "half-diagonal), which tracking took for a pinhole: tracking again on the images "
               f"undistorted with it (focal {focal:.1f} px)")
    return {"focal_by_tracking": tracking, "model_focal": focal, "distortion": {"k1": k1, "k2": k2},
            "largest_shift_px": shift, "model": section["intrinsics"]["model"],
            "mean_reprojection_error_px": section["mean_reprojection_error_px"],
            "message": message}


def run(paths: RunPaths, cfg: Config, *, overwrite: bool = False, quiet: bool = False) -> dict:
    """Reconstruct ``paths.input`` into ``paths.out``; returns the report (also report.json)."""
    out = paths.out.resolve()
    _check_out(out, overwrite)
    try:
        check_export_size(cfg.sparse.export_size)
    except ValueError as exc:
        raise InputError(f"{exc} (--export-size or sparse.export_size)") from None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)
    progress = _Progress(quiet)
    t_start = time.perf_counter()
    try:
        with _file_log(tmp / "log.txt", quiet) as events:
            LOG.info("lgu-recon %s on %s -> %s", __version__, paths.input, out)
            LOG.info("config: %s", json.dumps(cfg.to_dict()))
            # a network and its weights are checked before the frames are read; the classical
            # matcher is made once they are, for their kind
            matcher = None if cfg.matcher.name == "classical" else make_matcher(cfg)
            meter = StageMeter()
            size = tuple(cfg.input.image_size) if cfg.input.image_size else None
            with meter.stage("loading") as loading:
                seq = open_sequence(paths.input, calib=paths.calib, depth_dir=paths.depth,
                                    depth_scale=cfg.input.depth_scale, use_depth=not cfg.input.mono,
                                    start=cfg.input.start, end=cfg.input.end, stride=cfg.input.stride,
                                    working_size=size, target_area=cfg.input.target_area,
                                    depth_max=cfg.sensor.range_max,
                                    progress=lambda d, n: progress("loading", d, n))
                offset = colour_offset(depth_sample(seq), cfg.sensor) if seq.has_depth else None
                sensor_depth = sensor_report(seq.depth_stats, cfg.sensor, offset)
                loading.frames += len(seq)
            if sensor_depth:
                LOG.info("sensor depth: %.1f%% of pixels valid, %.1f%% beyond the range (dropped)%s",
                         100 * sensor_depth["valid_fraction"], 100 * sensor_depth["beyond_range_dropped"],
                         "" if offset is None else f"; against the colour {offset.dx:+.1f}, "
                                                   f"{offset.dy:+.1f} px (x, y)")
            load_warnings = list(seq.warnings) + [w for w in [offset_warning(offset, seq.source)] if w]
            for w in load_warnings:
                LOG.warning(w)
            LOG.info("%d frames at %dx%d, intrinsics %s (%s)", len(seq), seq.size[1], seq.size[0],
                     np.round(seq.intrinsics, 3).tolist(), seq.calibration.source)
            given = seq
            kind = cfg.input.kind_of(seq.kind)
            if matcher is None:
                matcher = make_matcher(cfg, kind, seq.has_depth, seq.size)
            if cfg.matcher.name == "classical" and not cfg.matcher.classical.settled:
                LOG.info("matcher.classical auto: remeasure %.1f grid px, flow scale %g for %s at %dx%d",
                         matcher.options.remeasure, matcher.options.scale,
                         auto_kind(kind, seq.has_depth), seq.size[1], seq.size[0])
            segments = track(paths.input, seq, cfg, matcher, progress, meter)
            # each segment's sequence, with its camera (estimated by tracking, refined by the model)
            cameras = [segment_camera(seq, r) for r in segments]
            sections, dense, first_pass = [], None, None
            if cfg.maps.enabled and cfg.maps.colmap:
                segments, cameras, sections, dense = model_segments(segments, cameras, cfg, tmp,
                                                                    progress, meter)
                lens = retrack_camera(given, cameras[0], sections[0], cfg.calibration)
                if lens is not None:  # tracking assumed a pinhole; the lens bends it: again
                    first_pass = first_pass_entry(given, segments[0], cameras[0], sections[0])
                    LOG.warning(first_pass["message"], extra={"event": "retracked"})
                    for folder in (IMAGES_DIR, "sparse"):
                        shutil.rmtree(tmp / folder, ignore_errors=True)
                    seq = undistort_sequence(given, lens.dist, lens, cameras[0].intrinsics)
                    matcher = make_matcher(cfg, kind, seq.has_depth, seq.size)
                    segments = track(paths.input, seq, cfg, matcher, progress, meter)
                    cameras = [segment_camera(seq, r) for r in segments]
                    segments, cameras, sections, dense = model_segments(segments, cameras, cfg,
                                                                        tmp, progress, meter)
            res = segments[0]
            LOG.info("%d keyframes, %d global-BA edges", len(res.keyframes), res.backend_edges)
            n_placed = sum(q.status != "lost" for q in res.quality)
            report = {
                "version": __version__,
                "input": str(paths.input),
                "frames": len(seq),
                "keyframes": len(res.keyframes),
                "frames_placed": n_placed,
                "frame_status": status_counts(res.quality),
                "segments": [segment_entry(r) for r in segments],
                "backend_edges": res.backend_edges,
                "matcher": matcher.name,
                # what the matcher ran with, its ``auto`` settings settled for the input's kind
                "matcher_options": (dataclasses.asdict(matcher.options)
                                    if isinstance(matcher, ClassicalMatcher) else None),
                "input_kind": kind,
                "device": str(cfg.device),
                "torch": torch.__version__,
                "host": platform.node(),
                "working_resolution": {"height": seq.size[0], "width": seq.size[1]},
                "original_resolution": {"height": seq.original_size[0], "width": seq.original_size[1]},
                "intrinsics": dict(zip(("fx", "fy", "cx", "cy"), map(float, given.intrinsics))),
                "intrinsics_source": given.calibration.source,
                "focal_guessed": bool(given.calibration.guessed),
                "timestamps_from": seq.timestamp_source,
                "scale": "metric" if res.metric else "arbitrary",
                "warnings": load_warnings + ([first_pass["message"]] if first_pass else []),
                "wall_time_s": {},  # filled at the end, with "profile"
                "config": cfg.to_dict(),
                "per_frame": [{"frame": i, "timestamp": float(seq.timestamps[i]), **q.to_dict()}
                              for i, q in enumerate(res.quality)],
            }
            if sensor_depth:
                report["sensor_depth"] = sensor_depth
            report["calibration"], warning = calibration_report(given, seq, res, first_pass)
            report["warnings"] += [warning] if warning else []
            if report["calibration"]["estimated"] and not sections:
                report["calibration"]["distortion"] = (
                    "not estimated: the lens is estimated by the sparse model, which this run did "
                    "not build (--no-maps or maps.colmap off); tracking took it for a pinhole")
            if sections:
                report["sparse"] = {**sections[0], "segments": sections[1:]}
                report["warnings"] += [w for section in sections for w in section["warnings"]]
            if cfg.maps.enabled:
                with meter.stage("maps", frames=sum(len(r.keyframes) for r in segments)):
                    report["maps"] = build_maps(res, cameras[0], cfg.maps, tmp, LOG,
                                                upsample_masks=_upsample_masks(matcher, res),
                                                dense=dense, sensor=cfg.sensor)
                    if len(segments) > 1:  # each further segment's own points and mesh
                        report["maps"]["segments"] = [
                            build_maps(r, s, cfg.maps, tmp, LOG,
                                       upsample_masks=_upsample_masks(matcher, r),
                                       sensor=cfg.sensor)
                            for r, s in zip(segments[1:], cameras[1:])]
                if report["maps"]["message"]:
                    LOG.warning(report["maps"]["message"])
            if matcher.weights():
                report["network"] = matcher.weights()
            if matcher.stats():
                report["matcher_memory"] = matcher.stats()
            with meter.stage("writing", frames=len(seq)):
                write_outputs(tmp, seq, segments, cfg)
            report["wall_time_s"] = {**{k: round(v, 3) for k, v in meter.seconds().items()},
                                     "total": round(time.perf_counter() - t_start, 3)}
            report["profile"] = meter.to_dict()
            report["peak_memory_mb"] = round(max(_peak_rss_mb(), meter.peak_rss_mb() or 0.0), 1)
            report["events"] = dict(sorted(events.counts.items()))
            write_text_atomic(tmp / "report.json", json.dumps(report, indent=2) + "\n")
            LOG.info(meter.summary())
            LOG.info("done in %.1f s", report["wall_time_s"]["total"])
        progress.close()
        _publish(tmp, out)
        return report
    except BaseException:
        progress.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
