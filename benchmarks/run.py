"""Benchmark lgu-recon against COLMAP (incremental) and GLOMAP (global) SfM on real sequences.

``python benchmarks/run.py [DATASET ...] [--out DIR] [--table FILE] [--skip-colmap] [--skip-lgu]
[--colmap-mappers incremental,global] [--lgu-modes rgbd,mono] [--reference-ops] [--end N]
[--stride S] [--timeout S] [--rendered-fovs 50,70,90] [--rendered-k1 -0.15]
[--[no-]rendered-rgbd]``

Datasets default to every folder of ``<repo>/../shared/data`` (skipped with a message when it
is absent), ``examples/room``, and the synthetic room rendered without depth at each horizontal
field of view of ``--rendered-fovs`` (:func:`rendered_room`, ``room_hfovNN``) and at 70 degrees
through a radial lens of each ``--rendered-k1`` (``room_hfov70_k1K``), and with the depth of a
Kinect-class sensor (:func:`rendered_rgbd_room`, ``room_rgbd_noise``: noise growing with the
square of the depth, no return at grazing incidence; ``--no-rendered-rgbd`` to skip); given
DATASETs, only those asked for.  The notes of every lgu-recon row on the synthetic room (all
of them seed 0) give its all-frame path length over the true one, the median distance of its
mesh to the room's true surfaces (the mesh placed by the frames' whole poses,
:func:`pose_alignment`), and for RGB-D its metric (SE3-aligned) ATE (issue 20).  Their ``calib.txt`` is the exact camera: their ``calibration withheld`` rows
measure the self-calibration over fields of view and through a lens (issue 16); the notes of
every row that estimated the camera give the mean and largest distance between the true and
the estimated ray of the input's pixels (:func:`lgu_recon.eval.camera.ray_error_px`, in pixels).  For each dataset, one after the other, every run is its own
child process (``OUT/<dataset>/<method>/``, its output in ``<method>.log``):

* ``lgu-recon run`` with each matcher of :data:`lgu_recon.pipeline.MATCHERS`, with the preset
  ``kitti`` for datasets named ``kitti*`` (and the full run once more with the defaults, no
  preset, as a user who does not know the presets runs it); a dataset with depth is run twice, RGB-D and
  ``--mono`` (the monocular run is the like-for-like comparison with SfM; ``--lgu-modes``);
  a dataset with a ``calib.txt`` is run once more (full, monocular) on a copy without it
  (:func:`withheld`: the focal length estimated, issue 16), whose notes give the estimate's error;
  with ``--reference-ops`` each trajectory-only run is repeated with the plain-torch reference
  ops (``LGU_RECON_EXT=0``), which measures what the compiled ops in ``csrc/`` buy;
* ``benchmarks/colmap_sfm.py`` with each ``--colmap-mappers`` entry (known intrinsics, SIFT at
  1024 px, sequential matching, see that module), and for a dataset with a ``calib.txt`` once
  more with ``--unknown-focal`` (COLMAP's own prior camera, focal and k1 refined: the baseline of
  the ``calibration withheld`` rows), whose notes give its focal's error.

Per run: wall time of the child process (start-up and imports included, the same for every
method), peak memory, frames with a pose / frames given, ATE RMSE after a Sim(3) alignment to
``groundtruth.txt`` (:func:`lgu_recon.eval.metrics.evaluate`, over the frames that have a pose),
ATE / ground-truth path length, and time and ATE as multiples of COLMAP incremental's.

Peak memory is the run's peak resident set size (``ru_maxrss``), reported by a tiny Python
wrapper (:data:`WRAPPER`, ``python -S``) that spawns the run and reaps it with ``os.wait4``: that
is one child's figure, where ``getrusage(RUSAGE_CHILDREN)`` would keep the maximum over all
children so far, and it does not need ``/usr/bin/time``.  The wrapper is needed because a
child's ``ru_maxrss`` also counts the peak RSS of the process that spawned it.

A run that fails (non-zero exit, timeout, unreadable output, evaluation error) becomes a row with
the error; the benchmark goes on.  Tables are printed per dataset and written, with a header
naming the machine, date and versions, to ``--table`` (default ``benchmarks/results.md``),
rewritten after every dataset.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
EXAMPLE = REPO / "examples" / "room"
DEFAULT_TABLE = HERE / "results.md"
COLMAP_SCRIPT = HERE / "colmap_sfm.py"
DEFAULT_TIMEOUT_S = 1800.0
DEFAULT_RENDERED_FOVS = (50.0, 70.0, 90.0)
"""Horizontal fields of view (degrees) the synthetic room is rendered at (issue 16's bar)."""
DEFAULT_RENDERED_K1 = (-0.15,)
"""Radial distortion of the lens the room is also rendered through (at 70 degrees)."""
RENDERED_FRAMES = 30
RENDERED_SIZE = (240, 320)
MAX_ERROR_CHARS = 140

sys.path.insert(0, str(HERE))
import colmap_sfm  # noqa: E402  (benchmarks/ is not a package)

import numpy as np  # noqa: E402

from lgu_recon.errors import InputError  # noqa: E402
from lgu_recon.eval.camera import Camera, exported_cameras, ray_error_px  # noqa: E402
from lgu_recon.eval.colmap import (image_timestamps, observation_errors,  # noqa: E402
                                   read_colmap_trajectory)
from lgu_recon.eval.metrics import associate, evaluate, path_length, umeyama  # noqa: E402
from lgu_recon.io.atomic import write_text_atomic  # noqa: E402
from lgu_recon.io.trajectory import read_tum  # noqa: E402

REFERENCE = "colmap incremental"
"""The method that the ratio columns divide by."""


@dataclass
class Run:
    """One benchmark run and its measurements (NaN / None where unavailable)."""

    method: str
    command: list[str]
    out: Path
    kind: str  # "lgu" or "colmap"
    env: dict[str, str] = field(default_factory=dict)  # set for the child on top of ours
    wall_s: float = math.nan
    peak_rss_mb: float = math.nan
    registered: int | None = None
    total: int | None = None
    ate_rmse: float = math.nan
    ate_over_path: float = math.nan
    worst_over_path: float = math.nan  # the largest per-frame error over the path
    matched: int | None = None
    reprojection_px: float = math.nan  # the sparse model's mean over its observations
    track_length: float = math.nan
    min_observations: int | None = None  # the fewest observations of a registered image
    error: str | None = None
    notes: list[str] = field(default_factory=list)


# --- machine and versions --------------------------------------------------------------------


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo``, else :func:`platform.processor`."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def machine_line() -> str:
    """The machine, the time and the versions, one line."""
    now = dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    return (f"Machine: {platform.node()}, {os.cpu_count()} CPUs, {cpu_model()}; {now}; "
            f"Python {platform.python_version()}, torch {version('torch')}, "
            f"pycolmap {version('pycolmap')}, lgu-recon {version('lgu-recon')}.")


def header_lines(argv: list[str]) -> list[str]:
    return [
        "# lgu-recon benchmark",
        "",
        machine_line(),
        "",
        f"Command: `python benchmarks/run.py {' '.join(argv)}`".rstrip() + ".",
        "",
        "Wall time and peak RSS are per child process (start-up included; RSS: `ru_maxrss` from "
        "`os.wait4` in a small wrapper process).  "
        "`registered` = frames with a pose / frames given.  ATE: RMSE after Sim(3) alignment "
        "to the ground truth over the frames with a pose; ATE/path divides by the ground-truth "
        f"path length.  `x {REFERENCE}`: time and ATE as multiples of COLMAP incremental's.",
    ]


# --- running children ------------------------------------------------------------------------


def _last_line(log: Path) -> str:
    """The last non-empty line of ``log`` (an ``error: ...`` line when there is one)."""
    try:
        lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    errors = [ln for ln in lines if ln.startswith("error:")]
    text = (errors or lines or [""])[-1]
    return text if len(text) <= MAX_ERROR_CHARS else text[: MAX_ERROR_CHARS - 3] + "..."


WRAPPER = """\
import json, os, sys
pid = os.posix_spawnp(sys.argv[2], sys.argv[2:], os.environ)
_, status, usage = os.wait4(pid, 0)
code = os.waitstatus_to_exitcode(status)
with open(sys.argv[1], "w") as fh:
    json.dump({"exit": code, "maxrss": usage.ru_maxrss}, fh)
sys.exit(code if code >= 0 else 128 - code)
"""
"""Runs ``argv[2:]`` and writes its exit code and ``ru_maxrss`` to ``argv[1]``.  A child's
``ru_maxrss`` includes the peak RSS of the process that spawned it (Linux records the old
address space's high-water mark at ``exec``, and ``subprocess`` spawns with ``vfork``), so
measuring the child of this large benchmark process directly would report at least the
benchmark's own peak; this ~10 MB interpreter (``python -S``, no imports beyond ``json``) is
the spawning process instead."""


def run_child(cmd: list[str], log: Path, timeout_s: float,
              env: dict[str, str] | None = None) -> tuple[int | None, float, float]:
    """Run ``cmd`` through :data:`WRAPPER` (stdout and stderr to ``log``), with ``env`` added
    to this process's environment, and wait for it.

    Returns:
        ``(exit code or None on timeout, wall seconds, peak RSS in MB)``; the RSS is NaN when
        the wrapper could not report it (timeout).
    """
    usage_file = log.with_name(log.name + ".rusage.json")
    usage_file.unlink(missing_ok=True)
    wrapped = [sys.executable, "-S", "-c", WRAPPER, str(usage_file), *cmd]
    with open(log, "wb") as fh:
        t0 = time.perf_counter()
        proc = subprocess.Popen(wrapped, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO,
                                start_new_session=True, env={**os.environ, **(env or {})})
        try:
            proc.wait(timeout=timeout_s)
            timed_out = False
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)  # the wrapper's own session: it and the run
            proc.wait()
            timed_out = True
        wall = time.perf_counter() - t0
    rss_mb = math.nan
    try:
        info = json.loads(usage_file.read_text())
        # ru_maxrss is in KiB on Linux, in bytes on macOS.
        rss_mb = info["maxrss"] / (1024.0 * 1024.0 if sys.platform == "darwin" else 1024.0)
    except (OSError, ValueError, KeyError):
        pass
    return (None if timed_out else proc.returncode), wall, rss_mb


def execute(run: Run, timeout_s: float) -> None:
    """Run ``run.command`` and fill in time, memory and (on failure) the error."""
    log = run.out.with_name(run.out.name + ".log")
    code, run.wall_s, run.peak_rss_mb = run_child(run.command, log, timeout_s, run.env)
    if code is None:
        run.error = f"timeout after {timeout_s:g} s (log {log.name})"
    elif code != 0 and not (run.kind == "colmap" and code == 1):  # 1: nothing registered
        run.error = f"exit {code}: {_last_line(log) or 'no output'}"


# --- scoring ---------------------------------------------------------------------------------


def _short(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= MAX_ERROR_CHARS else text[: MAX_ERROR_CHARS - 3] + "..."


def pycolmap_model_size(model_dir: Path) -> tuple[int, int]:
    """``(H, W)`` of the (first) camera of the COLMAP model in ``model_dir``."""
    import pycolmap

    camera = next(iter(pycolmap.Reconstruction(str(model_dir)).cameras.values()))
    return camera.height, camera.width


def model_figures(run: Run, model_dir: Path) -> None:
    """The sparse model's figures, measured the same way for every method: the mean reprojection
    error of all observations, the mean track length, the fewest observations of an image."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    errors = observation_errors(rec)
    values = [e for e in errors.values() if len(e)]
    run.reprojection_px = float(np.concatenate(values).mean()) if values else math.nan
    run.track_length = float(rec.compute_mean_track_length()) if rec.num_points3D() else math.nan
    run.min_observations = min((len(e) for e in errors.values()), default=0)
    width = max(c.width for c in rec.cameras.values())
    run.notes.append(f"model images {width} px wide")


def true_focal(dataset: Path) -> float | None:
    """fx of ``dataset``'s ``calib.txt`` (input pixels), None without one."""
    calib = dataset / "calib.txt"
    return float(calib.read_text().split()[0]) if calib.is_file() else None


def focal_note(label: str, focal: float, truth: float) -> str:
    return f"{label} {focal:.1f} px ({100 * (focal / truth - 1):+.2f} %)"


def ray_note(dataset: Path, cameras: list[Camera], size: tuple[int, int]) -> str:
    """The estimated camera chain's ray error against ``dataset``'s ``calib.txt``."""
    values = [float(v) for v in (dataset / "calib.txt").read_text().split()]
    error = ray_error_px(Camera(tuple(values[:4]), tuple(values[4:])), cameras, size)
    return f"rays {error['mean']:.2f}/{error['max']:.2f} px (mean/max)"


def score(run: Run, dataset: Path) -> None:
    """Read the run's poses and counts and, with ground truth, its ATE."""
    try:
        if run.kind == "lgu":
            est = read_tum(run.out / "trajectory.txt")
            report = json.loads((run.out / "report.json").read_text())
            run.registered, run.total = len(est), int(report["frames"])
            run.notes.append(f"{report.get('keyframes', '?')} keyframes")
            run.notes.append(f"internal {report['wall_time_s']['total']:.1f} s")
            estimate = report.get("calibration", {}).get("estimate")
            true_fx = true_focal(dataset)
            if estimate and true_fx:
                refined = report.get("sparse", {}).get("intrinsics", {})
                run.notes.append(focal_note("focal by tracking", estimate["fx"], true_fx))
                if refined.get("refined"):  # the model's camera: the estimate, refined
                    final = estimate["fx"] * (1 + refined["focal_change"])
                    run.notes.append(focal_note("refined by the model", final, true_fx))
                    lens = refined.get("distortion")
                    if report["calibration"].get("first_pass"):
                        run.notes.append("tracked again undistorted")
                    if lens:
                        run.notes.append(f"k1 {lens['k1']:+.4f}")
                    size = (report["original_resolution"]["height"],
                            report["original_resolution"]["width"])
                    run.notes.append(ray_note(dataset, exported_cameras(report), size))
            if (run.out / "sparse" / "0").is_dir():
                model_figures(run, run.out / "sparse" / "0")
        else:
            info = json.loads((run.out / "sfm.json").read_text())
            run.registered, run.total = int(info["registered"]), int(info["total"])
            if not info.get("model"):
                raise InputError("no model was built")
            model_figures(run, Path(info["model"]))
            true_fx = true_focal(dataset)
            if info["camera_model"] == "SIMPLE_RADIAL" and true_fx:  # f cx cy k1
                f, cx, cy, k1 = info["camera_params"]
                run.notes.append(focal_note("focal", f, true_fx) + f", k1 {k1:+.4f}")
                rec = pycolmap_model_size(Path(info["model"]))
                offset = 0.5  # COLMAP's pixel centres
                run.notes.append(ray_note(dataset, [Camera((f, f, cx - offset, cy - offset),
                                                           (k1,))], rec))
            est = read_colmap_trajectory(Path(info["model"]), image_timestamps(dataset))
            run.notes.append(f"{info['num_points3D']} points")
            if info.get("num_models", 1) > 1:
                run.notes.append(f"{info['num_models']} models, largest kept")
    except (OSError, ValueError, KeyError, InputError) as exc:
        run.error = f"output: {_short(exc)}"
        return
    gt_path = dataset / "groundtruth.txt"
    if not gt_path.is_file():
        run.notes.append("no ground truth")
        return
    try:
        res = evaluate(est, read_tum(gt_path), align="sim3", est_name=run.method,
                       ref_name=str(gt_path))
    except (InputError, ValueError) as exc:
        run.error = f"eval: {_short(exc)}"
        return
    run.ate_rmse, run.ate_over_path, run.matched = res.ate_rmse, res.ate_over_path, res.matched
    run.worst_over_path = res.ate_max / res.path_length if res.path_length > 0 else math.nan
    if res.matched != run.registered:
        run.notes.append(f"{res.matched} matched to GT")
    if run.kind == "lgu" and is_room(dataset):
        run.notes.extend(room_notes(run, est, read_tum(gt_path)))


def is_room(dataset: Path) -> bool:
    """Whether ``dataset`` is the synthetic room of seed 0 (``examples/room`` and every room this
    script renders), whose true surfaces :func:`room_notes` measures against."""
    return dataset.name.startswith("room")


def room_notes(run: Run, est, gt) -> list[str]:
    """For a lgu-recon run on the synthetic room: the all-frame path length over the true one, the
    median distance of ``mesh.ply`` to the true surfaces, and for RGB-D the metric ATE.  The
    trajectory is aligned by SE3 where RGB-D (metric), by Sim3 otherwise; the mesh by
    :func:`pose_alignment`."""
    import trimesh

    from lgu_recon.synthetic import make_scene, surface_distance

    metric = " rgbd" in run.method
    ie, ig = associate(est.timestamps, gt.timestamps, 0.02)
    T_est, T_gt = est.matrices()[ie], gt.matrices()[ig]
    p_est, p_gt = T_est[:, :3, 3], T_gt[:, :3, 3]
    s, R, t = umeyama(p_est, p_gt, with_scale=not metric)
    aligned = s * p_est @ R.T + t
    notes = [f"path {path_length(aligned) / path_length(p_gt):.4f} of the true"]
    if metric:
        rmse = float(np.sqrt(np.mean(np.sum((aligned - p_gt) ** 2, axis=1))))
        notes.insert(0, f"metric ATE {1000 * rmse:.2f} mm")
    mesh = run.out / "mesh.ply"
    report = json.loads((run.out / "report.json").read_text())
    depth = report.get("maps", {}).get("depth", {}).get("median_depth")
    if mesh.is_file() and depth:
        vertices = np.asarray(trimesh.load(mesh).vertices, np.float64)
        if len(vertices):
            s, R, t = pose_alignment(T_est, T_gt, depth, with_scale=not metric)
            off = surface_distance(make_scene(0), s * vertices @ R.T + t)
            notes.append(f"mesh median {1000 * float(np.median(off)):.1f} mm off the true surfaces")
    return notes


def pose_alignment(T_est: np.ndarray, T_gt: np.ndarray, depth: float,
                   with_scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)`` taking the run's world onto the true one by the frames' whole poses
    ``(N, 4, 4)``: Umeyama over the camera centres and the points ``depth`` (the run's median
    scene depth, in its units; scaled by the centres' Sim3 on the true side) along each camera's
    three axes.  The centres alone leave the roll about a nearly straight path to their noise
    (the 30-frame room walk, RGB-D: 3 mrad, 15 mm at 5 m, measured against 0.1-1.0 mrad from the poses),
    and a mesh placed by them is off by that, not by its own error."""
    scale, _, _ = umeyama(T_est[:, :3, 3], T_gt[:, :3, 3], with_scale=with_scale)

    def points(T: np.ndarray, d: float) -> np.ndarray:
        centres = T[:, :3, 3]
        return np.concatenate([centres] + [centres + d * T[:, :3, k] for k in range(3)])

    return umeyama(points(T_est, depth), points(T_gt, scale * depth), with_scale=with_scale)


# --- planning --------------------------------------------------------------------------------


def has_depth(dataset: Path) -> bool:
    return (dataset / "depth.txt").is_file() or (dataset / "depth").is_dir()


def preset_for(dataset: Path) -> str | None:
    return "kitti" if dataset.name.lower().startswith("kitti") else None


def withheld(dataset: Path, base: Path) -> Path:
    """``base/calibration_withheld``: ``dataset`` without its ``calib.txt`` (links to its images,
    depth and lists)."""
    copy = base / "calibration_withheld"
    for sub in ("rgb", "depth"):
        if (dataset / sub).is_dir():
            (copy / sub).mkdir(parents=True, exist_ok=True)
            for f in sorted((dataset / sub).iterdir()):
                if not (copy / sub / f.name).exists():
                    (copy / sub / f.name).symlink_to(f.resolve())
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        if (dataset / name).is_file():
            (copy / name).write_text((dataset / name).read_text())
    return copy


def plan(
    dataset: Path, base: Path, args: argparse.Namespace, matchers: tuple[str, ...]
) -> list[Run]:
    """The runs for one dataset, in order: lgu-recon (each matcher and mode), then COLMAP."""
    runs = []
    select: list[str] = []
    if args.end is not None:
        select += ["--end", str(args.end)]
    if args.stride != 1:
        select += ["--stride", str(args.stride)]
    preset = preset_for(dataset)
    modes = [m for m in args.lgu_modes if m == "mono" or has_depth(dataset)] or ["mono"]
    for matcher in () if args.skip_lgu else matchers:
        if matcher != "classical" and args.weights is None:
            print(f"[{dataset.name}] lgu-recon {matcher}: skipped (needs --weights FILE)")
            continue
        for mode in modes:
            # the full run (maps and exports), and the trajectory only, which is what SfM
            # delivers; that one also with the reference ops where asked; where the dataset has
            # a preset, the full run also without it, as a user who knows no presets runs it
            variants = [("", [], {}, preset, dataset),
                        (", trajectory only", ["--no-maps"], {}, preset, dataset)]
            if preset:
                variants.append((", no preset", [], {}, None, dataset))
            if args.reference_ops:
                variants.append((", trajectory only, torch reference ops", ["--no-maps"],
                                 {"LGU_RECON_EXT": "0"}, preset, dataset))
            if mode == "mono" and (dataset / "calib.txt").is_file():
                variants.append((", calibration withheld", [], {}, preset,
                                 withheld(dataset, base)))
            for suffix, extra, env, preset, source in variants:
                tag = f"lgu-recon {matcher} {mode}{suffix}"
                out = base / tag.replace(" ", "_").replace(",", "")
                cmd = [sys.executable, "-m", "lgu_recon.cli", "run", str(source), "--out", str(out),
                       "--matcher", matcher, "--quiet", "--overwrite", *select, *extra]
                if matcher != "classical":
                    cmd += ["--weights", str(args.weights)]
                if preset:
                    cmd += ["--pipeline", preset]
                if mode == "mono" and has_depth(dataset):
                    cmd.append("--mono")
                run = Run(tag, cmd, out, "lgu", env)
                if preset:
                    run.notes.append(f"preset {preset}")
                runs.append(run)
    if not args.skip_colmap:
        unknown = [""] + ([", focal unknown"] if (dataset / "calib.txt").is_file() else [])
        for suffix in unknown:
            for mapper in args.colmap_mappers:
                out = base / f"colmap_{mapper}{'_unknown_focal' if suffix else ''}"
                cmd = [sys.executable, str(COLMAP_SCRIPT), str(dataset), str(out), "--mapper",
                       mapper, "--overwrite", *select] + (["--unknown-focal"] if suffix else [])
                runs.append(Run(f"colmap {mapper}{suffix}", cmd, out, "colmap"))
    return runs


def rendered_room(base: Path, hfov_deg: float, k1: float = 0.0) -> Path:
    """``base/room_hfovNN[_k1K]``: the synthetic room's ``walk`` (seed 0, as ``examples/room``),
    rendered at ``hfov_deg`` degrees across (through a radial lens ``k1`` where non-zero) without
    depth, with its exact ``calib.txt`` and ground truth; rendered once (kept where it is already
    complete)."""
    from lgu_recon.synthetic import render_sequence, write_tum_folder

    folder = base / (f"room_hfov{hfov_deg:g}" + (f"_k1{k1:g}" if k1 else ""))
    if not (folder / "groundtruth.txt").is_file():  # written last
        seq = render_sequence(n_frames=RENDERED_FRAMES, size=RENDERED_SIZE, hfov_deg=hfov_deg,
                              path="walk", seed=0, dist=(k1, 0.0) if k1 else ())
        write_tum_folder(seq, folder, depth=False)
    return folder


def rendered_rgbd_room(base: Path) -> Path:
    """``base/room_rgbd_noise``: the room as ``examples/room`` renders it (seed 0, 60 degrees), with
    the depth a Kinect-class sensor returns (:class:`lgu_recon.synthetic.DepthNoise`'s defaults,
    the noise seeded); rendered once (kept where it is already complete)."""
    from dataclasses import replace

    from lgu_recon.synthetic import DepthNoise, render_sequence, sensor_depth, write_tum_folder

    folder = base / "room_rgbd_noise"
    if not (folder / "groundtruth.txt").is_file():  # written last
        seq = render_sequence(n_frames=RENDERED_FRAMES, size=RENDERED_SIZE, path="walk", seed=0)
        rng = np.random.default_rng(0)
        depths = np.stack([sensor_depth(d, seq.intrinsics, rng, DepthNoise()) for d in seq.depths])
        write_tum_folder(replace(seq, depths=depths), folder)
    return folder


# --- tables ----------------------------------------------------------------------------------


def _fmt(value: float, spec: str, suffix: str = "") -> str:
    return f"{value:{spec}}{suffix}" if value is not None and math.isfinite(value) else "n/a"


def _ratio(value: float, ref: float) -> str:
    if not (math.isfinite(value) and math.isfinite(ref)) or ref <= 0:
        return "n/a"
    return f"{value / ref:.2f}"


def table(dataset: Path, runs: list[Run]) -> str:
    ref = next((r for r in runs if r.method == REFERENCE and r.error is None), None)
    ref_time = ref.wall_s if ref else math.nan
    ref_ate = ref.ate_rmse if ref else math.nan
    cols = ["method", "wall s", "peak RSS MB", "registered", "ATE RMSE m", "ATE/path",
            "worst/path", f"time x {REFERENCE}", f"ATE x {REFERENCE}", "reproj px", "track len",
            "min obs", "notes"]
    rows = []
    for r in runs:
        reg = f"{r.registered}/{r.total}" if r.registered is not None else "n/a"
        notes = "; ".join(([f"FAILED: {r.error}"] if r.error else []) + r.notes)
        rows.append([
            r.method, _fmt(r.wall_s, ".1f"), _fmt(r.peak_rss_mb, ".0f"), reg,
            _fmt(r.ate_rmse, ".4f"), _fmt(100.0 * r.ate_over_path, ".2f", " %"),
            _fmt(100.0 * r.worst_over_path, ".2f", " %"),
            _ratio(r.wall_s, ref_time), _ratio(r.ate_rmse, ref_ate),
            _fmt(r.reprojection_px, ".3f"), _fmt(r.track_length, ".2f"),
            str(r.min_observations) if r.min_observations is not None else "n/a",
            notes.replace("|", "/"),
        ])
    widths = [max(len(c), *(len(row[i]) for row in rows)) if rows else len(c)
              for i, c in enumerate(cols)]

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(f"{c:<{w}}" for c, w in zip(cells, widths)) + " |"

    out = [f"## {dataset.name}", "", f"`{dataset}`", "", line(cols),
           "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    out += [line(row) for row in rows]
    return "\n".join(out)


def error_table(dataset: Path, message: str) -> str:
    return "\n".join([f"## {dataset.name}", "", f"`{dataset}`", "", "| method | error |",
                      "|---|---|", f"| (all) | FAILED: {message} |"])


# --- main ------------------------------------------------------------------------------------


def default_datasets() -> list[Path]:
    datasets = []
    if SHARED_DATA.is_dir():
        datasets += sorted(d for d in SHARED_DATA.iterdir() if d.is_dir())
    else:
        print(f"note: {SHARED_DATA} not found; skipping the shared datasets", flush=True)
    if EXAMPLE.is_dir():
        datasets.append(EXAMPLE)
    return datasets


def parse_args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("datasets", nargs="*", type=Path, metavar="DATASET",
                    help=f"dataset folders (default: every folder of {SHARED_DATA}, plus "
                         "examples/room)")
    ap.add_argument("--out", type=Path, help="folder for all run outputs (default: a new "
                    "temporary folder)")
    ap.add_argument("--table", type=Path, default=DEFAULT_TABLE,
                    help="markdown file for the tables (default: benchmarks/results.md)")
    ap.add_argument("--skip-colmap", action="store_true", help="only run lgu-recon")
    ap.add_argument("--skip-lgu", action="store_true", help="only run COLMAP")
    ap.add_argument("--weights", type=Path, help="checkpoint for the droid / lgu matchers "
                    "(without it they are skipped)")
    ap.add_argument("--colmap-mappers", default="incremental,global",
                    help="comma-separated COLMAP mappers to run (incremental, global)")
    ap.add_argument("--lgu-modes", default="rgbd,mono",
                    help="lgu-recon runs for a dataset with depth: rgbd, mono or both "
                         "(default rgbd,mono); a dataset without depth always gets one mono run")
    ap.add_argument("--reference-ops", action="store_true",
                    help="repeat each trajectory-only lgu-recon run with the torch reference ops "
                         "(LGU_RECON_EXT=0)")
    ap.add_argument("--end", type=int, help="use the frames before this index only (all runs)")
    ap.add_argument("--stride", type=int, default=1, help="use every N-th frame (all runs)")
    ap.add_argument("--rendered-fovs", default=None,
                    help="comma-separated horizontal fields of view (degrees) to render the "
                         "synthetic room at and benchmark (default "
                         f"{','.join(f'{v:g}' for v in DEFAULT_RENDERED_FOVS)} when no DATASET "
                         "is given, else none; '' for none)")
    ap.add_argument("--rendered-k1", default=None,
                    help="comma-separated radial distortions k1 to render the room at 70 degrees "
                         "through (default "
                         f"{','.join(f'{v:g}' for v in DEFAULT_RENDERED_K1)} when no DATASET is "
                         "given, else none; '' for none)")
    ap.add_argument("--rendered-rgbd", action=argparse.BooleanOptionalAction, default=None,
                    help="also render the room with a noisy sensor's depth (room_rgbd_noise) and "
                         "benchmark it (default: when no DATASET is given)")
    ap.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                    help=f"seconds per run before it is killed (default {DEFAULT_TIMEOUT_S:g})")
    args = ap.parse_args(argv)
    mappers = [m.strip() for m in args.colmap_mappers.split(",") if m.strip()]
    bad = [m for m in mappers if m not in colmap_sfm.MAPPERS]
    if bad:
        ap.error(f"unknown COLMAP mapper(s) {', '.join(bad)}; choose from "
                 f"{', '.join(colmap_sfm.MAPPERS)}")
    args.colmap_mappers = mappers
    modes = [m.strip() for m in args.lgu_modes.split(",") if m.strip()]
    if not modes or any(m not in ("rgbd", "mono") for m in modes):
        ap.error(f"--lgu-modes {args.lgu_modes!r}: give rgbd, mono or rgbd,mono")
    args.lgu_modes = list(dict.fromkeys(modes))
    if args.rendered_fovs is None:
        args.rendered_fovs = [] if args.datasets else list(DEFAULT_RENDERED_FOVS)
    else:
        try:
            args.rendered_fovs = [float(v) for v in args.rendered_fovs.split(",") if v.strip()]
        except ValueError:
            ap.error(f"--rendered-fovs {args.rendered_fovs!r}: give degrees such as 50,70,90")
        if any(not 10 <= v <= 150 for v in args.rendered_fovs):
            ap.error("--rendered-fovs: each field of view must lie in 10-150 degrees")
    if args.rendered_rgbd is None:
        args.rendered_rgbd = not args.datasets
    if args.rendered_k1 is None:
        args.rendered_k1 = [] if args.datasets else list(DEFAULT_RENDERED_K1)
    else:
        try:
            args.rendered_k1 = [float(v) for v in args.rendered_k1.split(",") if v.strip()]
        except ValueError:
            ap.error(f"--rendered-k1 {args.rendered_k1!r}: give distortions such as -0.15")
        if any(not -0.5 <= v <= 0.5 for v in args.rendered_k1):
            ap.error("--rendered-k1: each k1 must lie in -0.5..0.5")
    if args.end is not None and args.end < 1:
        ap.error("--end must be >= 1")
    if args.stride < 1:
        ap.error("--stride must be >= 1")
    return args


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    from lgu_recon.pipeline import MATCHERS

    datasets = [d.resolve() for d in args.datasets] or default_datasets()
    out_root = args.out.resolve() if args.out else Path(tempfile.mkdtemp(prefix="lgu-bench-"))
    out_root.mkdir(parents=True, exist_ok=True)
    print(f"outputs in {out_root}", flush=True)
    for hfov in args.rendered_fovs:
        print(f"rendering the synthetic room at {hfov:g} degrees ...", flush=True)
        datasets.append(rendered_room(out_root / "rendered", hfov))
    for k1 in args.rendered_k1:
        print(f"rendering the synthetic room at 70 degrees through a lens of k1 {k1:g} ...",
              flush=True)
        datasets.append(rendered_room(out_root / "rendered", 70.0, k1))
    if args.rendered_rgbd:
        print("rendering the synthetic room with a noisy sensor's depth ...", flush=True)
        datasets.append(rendered_rgbd_room(out_root / "rendered"))
    sections = ["\n".join(header_lines(argv))]

    def flush_table() -> None:
        args.table.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.table, "\n\n".join(sections) + "\n")

    for dataset in datasets:
        if not dataset.is_dir():
            text = error_table(dataset, f"dataset folder {dataset} not found")
            print(f"\n{text}\n", flush=True)
            sections.append(text)
            flush_table()
            continue
        base = out_root / dataset.name
        base.mkdir(parents=True, exist_ok=True)
        runs = plan(dataset, base, args, tuple(MATCHERS))
        for run in runs:
            print(f"[{dataset.name}] {run.method} ...", end=" ", flush=True)
            try:
                execute(run, args.timeout)
                if run.error is None:
                    score(run, dataset)
            except Exception as exc:  # a broken run must not stop the benchmark
                run.error = f"{type(exc).__name__}: {_short(exc)}"
            status = f"FAILED ({run.error})" if run.error else f"ATE {_fmt(run.ate_rmse, '.4f')} m"
            print(f"{_fmt(run.wall_s, '.1f')} s, {_fmt(run.peak_rss_mb, '.0f')} MB, {status}",
                  flush=True)
        text = table(dataset, runs)
        print(f"\n{text}\n", flush=True)
        sections.append(text)
        flush_table()
    print(f"tables written to {args.table}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
