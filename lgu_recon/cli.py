"""Command line: ``lgu-recon INPUT --out OUT`` (the run) and ``lgu-recon eval OUT --gt FILE``.

Bad input prints one line ``error: ...`` naming the file and the fix, and exits with code 2.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click

from . import __version__
from .config.model import SEMANTICS
from .config.options import INTRINSICS_MODES
from .errors import InputError, TrackingError

EXIT_INPUT = 2
EXIT_TRACKING = 3


class _DefaultRun(click.Group):
    """A group whose first argument, when it is not a subcommand, goes to ``run``."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h", "--version"):
            args = ["run", *args]
        return super().parse_args(ctx, args)


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(EXIT_INPUT)


def _image_size(value: str | None) -> list[int] | None:
    if value is None:
        return None
    try:
        w, h = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"{value!r}: expected WIDTHxHEIGHT, e.g. 512x384") from None
    return [h, w]


def _options(*decorators):
    """Several click options as one decorator, in the order given (as they appear in --help)."""
    def apply(f):
        for decorator in reversed(decorators):
            f = decorator(f)
        return f
    return apply


# the options ``run`` and ``batch`` share (batch passes them on to every sequence's run)
MATCHERS = ("classical", "droid", "lgu")
_SELECTION = _options(
    click.option("--stride", type=int, help="Use every N-th frame."),
    click.option("--start", type=int, help="First frame index."),
    click.option("--end", type=int, help="Stop before this frame index."),
    click.option("--image-size", help="Working resolution WIDTHxHEIGHT (multiples of 8)."),
)
_WEIGHTS = click.option("--weights", type=click.Path(path_type=Path),
                        help="Network checkpoint for --matcher droid|lgu.")
_MAP_SWITCHES = _options(
    click.option("--no-maps", is_flag=True, default=None,
                 help="Trajectory only: no depth, point cloud, mesh or COLMAP model."),
    click.option("--no-mesh", is_flag=True, default=None, help="Skip the TSDF mesh."),
)


@click.group(cls=_DefaultRun, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="lgu-recon")
def main() -> None:
    """Offline 3D reconstruction with LGU-SLAM.

    \b
      lgu-recon INPUT --out OUT [options]   track a folder of images, a video or a TUM-style folder
      lgu-recon eval OUT --gt FILE          compare OUT/trajectory.txt with ground truth
      lgu-recon weights FILE                which checkpoint layout FILE has, and whether it loads
      lgu-recon batch MANIFEST --out DIR    many sequences, one process each, resumable (summary.csv)
      lgu-recon doctor                      versions, devices, and which implementation each op runs
      lgu-recon train --data DIR --out CKPT train the LGU modules (from droid.pth) on posed RGB-D clips
    """


@main.command("run")
@click.argument("input_path", metavar="INPUT", type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path), help="Output folder (must not exist unless --overwrite).")
@click.option("--config", "config_file", type=click.Path(path_type=Path), help="YAML file overriding config.yaml's defaults.")
@click.option("--pipeline", help="Named preset from lgu_recon/presets/ (e.g. kitti, tum-rgbd).")
@click.option("--calib", type=click.Path(path_type=Path), help="Calibration file: fx fy cx cy [k1 k2 p1 p2 [k3]].")
@click.option("--depth", "depth_dir", type=click.Path(path_type=Path), help="Folder of 16-bit depth PNGs matching the images (RGB-D).")
@click.option("--depth-scale", type=float, help="Depth PNG units per metre (default 5000).")
@click.option("--mono", is_flag=True, default=None, help="Ignore depth even if present.")
@click.option("--kind", type=click.Choice(["auto", "video", "photos"]),
              help="Photos make every image a keyframe candidate (default auto: photos when frames are 0.5 s or more apart or have no capture times).")
@_SELECTION
@click.option("--matcher", type=click.Choice(MATCHERS),
              help="Correspondence model: classical (no weights) or the droid / lgu network.")
@_WEIGHTS
@click.option("--lgu-semantics", type=click.Choice(SEMANTICS),
              help="Rules an LGU checkpoint runs under: auto (default) reads NAME.json beside NAME.pth "
                   "(lgu-recon train writes it) and takes a file without one as LGU-SLAM's; "
                   "upstream: LGU-SLAM's code; lgu-recon: lgu-recon's.")
@click.option("--save-depth", type=click.Choice(["png", "npy"]), help="Also write keyframe depth maps (OUT/depth/).")
@click.option("--colmap-format", type=click.Choice(["binary", "text"]), help="COLMAP model format (default binary).")
@click.option("--colmap-images", type=click.Choice(["all", "keyframes"]), help="Register every input frame (default) or keyframes only.")
@click.option("--export-size", metavar="full|working|LONG_SIDE",
              help="Size of the exported images and of the COLMAP model's camera (default full: the input's).")
@click.option("--no-refine", is_flag=True, default=None,
              help="Keep the SLAM's poses: no bundle adjustment of the measured tracks.")
@click.option("--intrinsics", type=click.Choice(INTRINSICS_MODES),
              help="auto (default): refine when the focal was guessed or read from EXIF, else fixed; "
                   "fixed: the calibration as given; refine: tracking estimates the focal length and "
                   "the bundle adjustment refines it; the estimate replaces the calibration everywhere.")
@_MAP_SWITCHES
@click.option("--device", help="torch device, e.g. cpu or cuda:0.")
@click.option("--overwrite", is_flag=True, help="Replace an existing output folder.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars or warnings on the terminal.")
def run_cmd(input_path, out, config_file, pipeline, calib, depth_dir, depth_scale, mono, kind,
            stride, start, end, image_size, matcher, weights, lgu_semantics, save_depth, colmap_format,
            colmap_images, export_size, no_refine, intrinsics, no_maps, no_mesh, device, overwrite, quiet):
    """Track INPUT and write the trajectory, keyframes, plot and report into OUT."""
    from .config import load_config
    from .pipeline import RunPaths, run

    inp = {"depth_scale": depth_scale, "mono": mono, "kind": kind, "stride": stride, "start": start,
           "end": end, "image_size": _image_size(image_size)}
    overrides = {"input": {k: v for k, v in inp.items() if v is not None}}
    overrides["matcher"] = {k: v for k, v in (("name", matcher), ("weights", weights and str(weights))) if v}
    if lgu_semantics:
        overrides["matcher"]["network"] = {"lgu_semantics": lgu_semantics}
    maps = {"save_depth": save_depth, "colmap_format": colmap_format, "colmap_images": colmap_images,
            "enabled": None if no_maps is None else not no_maps, "mesh": None if no_mesh is None else not no_mesh}
    overrides["maps"] = {k: v for k, v in maps.items() if v is not None}
    sparse = {"export_size": export_size, "refine": None if no_refine is None else not no_refine}
    overrides["sparse"] = {k: v for k, v in sparse.items() if v is not None}
    if intrinsics:
        overrides["calibration"] = {"intrinsics": intrinsics}
    if device:
        overrides["device"] = device
    try:
        cfg = load_config(pipeline, config_file, overrides)
        report = run(RunPaths(input_path, out, calib, depth_dir), cfg, overwrite=overwrite, quiet=quiet)
    except InputError as e:
        _fail(str(e))
    except TrackingError as e:
        click.echo(f"error: tracking failed: {e}", err=True)
        sys.exit(EXIT_TRACKING)
    if not quiet:
        t = report["wall_time_s"]["total"]
        click.echo(f"{report['frames_placed']} of {report['frames']} frames placed, "
                   f"{report['keyframes']} keyframes, {t:.1f} s -> {out}")


@main.command("eval")
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--gt", required=True, type=click.Path(path_type=Path), help="Ground truth in TUM format.")
@click.option("--align", type=click.Choice(["sim3", "se3", "none"]), default=None,
              help="Alignment before ATE (default: sim3, or se3 when the run had metric scale).")
@click.option("--max-diff", type=float, default=0.02, show_default=True, help="Timestamp tolerance (s).")
@click.option("--colmap", "colmap_dir", type=click.Path(path_type=Path),
              help="Also judge this COLMAP model (e.g. OUT/sparse/0) with the same metric.")
@click.option("--images", "images_from", type=click.Path(path_type=Path),
              help="Dataset whose rgb.txt / image names give the model's timestamps (default: the run's input).")
def eval_cmd(out, gt, align, max_diff, colmap_dir, images_from):
    """Compare OUT/trajectory.txt with ground truth: ATE, RPE, scale; writes eval.json, eval.png."""
    import json

    from .eval.colmap import image_timestamps
    from .eval.report import evaluate_run, format_table

    report_path = out / "report.json"
    report = json.loads(report_path.read_text()) if report_path.is_file() else {}
    if align is None:
        align = "se3" if report.get("scale") == "metric" else "sim3"
    try:
        colmap = None
        if colmap_dir is not None:
            source = images_from or (Path(report["input"]) if "input" in report else None)
            if source is None:
                raise InputError(f"{report_path} not found: pass --images DATASET so the model's "
                                 "image names can be given timestamps")
            colmap = (colmap_dir, image_timestamps(source))
        result, model_result = evaluate_run(out, gt, align=align, max_diff=max_diff, colmap=colmap)
    except InputError as e:
        _fail(str(e))
    click.echo(format_table(result))
    if model_result is not None:
        click.echo(f"\nCOLMAP model {colmap_dir}:")
        click.echo(format_table(model_result))


@main.command("weights")
@click.argument("path", type=click.Path(path_type=Path))
def weights_cmd(path):
    """Say which layout a checkpoint has (droid.pth or LGU) and whether it loads."""
    from .model.checkpoints import describe_checkpoint

    try:
        click.echo(describe_checkpoint(path))
    except InputError as e:
        _fail(str(e))


@main.command("batch")
@click.argument("manifest", type=click.Path(path_type=Path))
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path),
              help="Batch folder: OUT/NAME per sequence, OUT/logs/, OUT/summary.csv.")
@click.option("--workers", type=int, help="Sequences run at once on the CPU (default 1).")
@click.option("--gpus", help="GPU ids, one worker each, e.g. 0,1 (an id twice: two workers on it).")
@click.option("--threads", type=click.IntRange(min=1), help="CPU threads per sequence (default: cores / workers).")
@click.option("--timeout", type=click.FloatRange(min=0, min_open=True), help="Seconds after which a sequence is killed and failed.")
@click.option("--force", is_flag=True, help="Redo sequences that finished in an earlier run.")
@click.option("--ray", "ray_address", metavar="ADDRESS",
              help="Run each sequence as a Ray task: auto, ray://HOST:10001 or local (needs lgu-recon[ray]).")
@click.option("--task-cpus", type=click.FloatRange(min=0), help="With --ray: CPUs per sequence (default 1).")
@click.option("--task-gpus", type=click.FloatRange(min=0), help="With --ray: GPUs per sequence (default 0).")
@click.option("--task-memory-mb", type=click.FloatRange(min=0), help="With --ray: memory per sequence (MB).")
@click.option("--pipeline", help="Preset for entries that name none.")
@click.option("--config", "config_file", type=click.Path(path_type=Path), help="YAML settings under every entry's own.")
@click.option("--mono", is_flag=True, default=None, help="Ignore depth in every sequence.")
@_SELECTION
@click.option("--matcher", type=click.Choice(MATCHERS), help="Correspondence model.")
@_WEIGHTS
@_MAP_SWITCHES
@click.option("--quiet", "-q", is_flag=True, help="No progress bar and no summary table on the terminal.")
def batch_cmd(manifest, out, workers, gpus, threads, timeout, force, ray_address, task_cpus, task_gpus,
              task_memory_mb, pipeline, config_file, mono, stride, start, end, image_size, matcher,
              weights, no_maps, no_mesh, quiet):
    """Run every sequence of MANIFEST (YAML, CSV, or a folder of sequence folders) into OUT/NAME.

    Each sequence runs in its own process; a rerun skips finished sequences and redoes the rest.
    Exit code 0: all done or skipped; 1: some failed (see OUT/summary.csv); 2: bad manifest.
    """
    from .batch import BatchOptions, ManifestError, run_batch, run_flags

    _image_size(image_size)  # a bad WxH is a usage error before any work
    flags = run_flags(mono=mono, stride=stride, start=start, end=end, image_size=image_size,
                      matcher=matcher, weights=weights, no_maps=no_maps, no_mesh=no_mesh)
    opts = BatchOptions(manifest=manifest, out=out, workers=workers, gpus=gpus, threads=threads,
                        timeout=timeout, force=force, quiet=quiet, pipeline=pipeline,
                        config=config_file, flags=flags, ray_address=ray_address, task_cpus=task_cpus,
                        task_gpus=task_gpus, task_memory_mb=task_memory_mb)
    try:
        code = run_batch(opts)
    except ManifestError as e:
        for line in e.problems:
            click.echo(f"error: {line}", err=True)
        sys.exit(EXIT_INPUT)
    except InputError as e:
        _fail(str(e))
    sys.exit(code)


@main.command("train")
@click.option("--data", required=True, help="TartanAir root, TUM-style RGB-D folder(s) with groundtruth.txt "
              "and calib.txt, or 'synthetic' (the rendered room).")
@click.option("--out", "-o", required=True, type=click.Path(path_type=Path),
              help="Checkpoint folder: <variant>_<step>.pth, state.pt, log.csv, loss.png.")
@click.option("--init", type=click.Path(path_type=Path), help="Start from droid.pth or an LGU checkpoint.")
@click.option("--config", "config_file", type=click.Path(path_type=Path), help="YAML overriding the training defaults.")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its state.pt.")
@click.option("--steps", type=click.IntRange(min=1), help="Optimiser steps (default 250000).")
@click.option("--batch", type=click.IntRange(min=1), help="Clips per step (default 2).")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), help="Peak learning rate (default 1.3e-4).")
@click.option("--trainable", type=click.Choice(["lgu", "all"]), help="Train the LGU modules only (default) or all.")
@click.option("--variant", type=click.Choice(["lgu", "droid"]), help="Network to train (default lgu).")
@click.option("--no-amp", is_flag=True, default=None, help="No fp16 autocast on CUDA.")
@click.option("--checkpoint-every", type=click.IntRange(min=1), help="Steps between checkpoints (default 1000).")
@click.option("--workers", type=click.IntRange(min=0), help="Data loader processes (default 2).")
@click.option("--device", help="torch device (default: cuda if available, else cpu).")
@click.option("--quiet", "-q", is_flag=True, help="No progress bar.")
def train_cmd(data, out, init, config_file, resume, steps, batch, lr, trainable, variant, no_amp,
              checkpoint_every, workers, device, quiet):
    """Train LGU-SLAM's modules (or all of DROID/LGU) with the paper's losses; see lgu_recon/train."""
    from .train.trainer import load_train_config, train

    try:
        cfg = load_train_config(config_file, steps=steps, batch=batch, lr=lr, trainable=trainable,
                                variant=variant, amp=None if no_amp is None else not no_amp,
                                checkpoint_every=checkpoint_every, workers=workers, device=device)
        last = train(cfg, data, out, init=init, resume=resume, progress=not quiet)
    except InputError as e:
        _fail(str(e))
    click.echo(f"wrote {last}")


@main.command("doctor")
@click.option("--no-build", is_flag=True, help="Do not build the compiled ops; report only.")
def doctor_cmd(no_build):
    """Versions, devices, and which implementation (compiled or torch reference) each op runs."""
    import importlib
    import platform

    import torch

    from .ops import build

    click.echo(f"lgu-recon {__version__}, Python {platform.python_version()}")
    click.echo(f"torch {torch.__version__} (CUDA {torch.version.cuda or 'none'})")
    for name in ("open3d", "pycolmap"):
        try:
            mod = importlib.import_module(name)
            click.echo(f"{name} {getattr(mod, '__version__', '?')}")
        except Exception as e:  # a broken install is what doctor is for
            click.echo(f"{name}: not importable ({type(e).__name__}: {e})")
    devices = ["cpu"] + [f"cuda:{i} ({torch.cuda.get_device_name(i)})"
                         for i in range(torch.cuda.device_count())]
    click.echo("devices: " + ", ".join(devices))
    click.echo(f"compiled ops cache: {build.cache_dir()}")
    for op, impl in build.implementations(build=not no_build).items():
        click.echo(f"  {op:<13} {impl}")


if __name__ == "__main__":
    main()
