"""``lgu-recon batch``: run every sequence of a manifest in its own process, resumably.

Layout of the batch folder ``DIR``:

* ``DIR/NAME/`` -- the run's output, written by ``python -m lgu_recon.cli INPUT --out DIR/NAME``
  (atomically: it appears only when the run finished);
* ``DIR/logs/NAME.log`` -- the child's stdout and stderr of the latest attempt;
* ``DIR/.status/NAME.json`` -- the status record (:class:`Record`): ``running``, ``done`` or
  ``failed`` with the one-line reason, times, frames, keyframes and ATE;
* ``DIR/.status/NAME.settings.yaml`` -- the merged settings the child runs with (``--config``);
* ``DIR/summary.csv`` -- one row per manifest entry, written atomically at the end.

A sequence counts as done only when its child exited with 0 and ``DIR/NAME/report.json``
exists.  On a rerun, done sequences whose settings did not change are skipped (``--force``
redoes them); everything else -- failed, killed half-way (its record still says ``running``),
or changed -- is cleaned up and run again.  One batch at a time may use ``DIR`` (a lock file),
so a ``running`` record found at start always belongs to a dead run.

Settings precedence for one sequence, lowest first: defaults < its preset (entry ``pipeline``,
else the manifest's ``defaults``, else ``--pipeline``) < the batch ``--config`` < the entry's
``config`` < its ``overrides`` < the run flags given to the batch (``--end``, ``--no-maps``...).
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import io
import os
import queue
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import click
from tqdm import tqdm

from ..config.options import BatchOptions
from ..errors import InputError
from ..io.atomic import write_text_atomic
from .jobs import Children, Job, Layout, Record, Report, execute, is_done, read_record
from .manifest import BatchDefaults, ManifestError, load_manifest
from .plan import output_problems, plan

SUMMARY_COLUMNS = ("name", "state", "reason", "seconds", "frames", "keyframes", "ate_rmse",
                   "ate_align", "peak_memory_mb", "started", "finished", "log", "out")


# ---------------------------------------------------------------------------------------------
# backends


def parse_gpus(text: str) -> list[str]:
    """``"0,1"`` -> ``["0", "1"]``; an id listed twice gives that GPU two workers."""
    ids = [g.strip() for g in text.split(",")]
    if not ids or any(not g or " " in g for g in ids):
        raise InputError(f"--gpus {text!r}: expected comma-separated GPU ids, e.g. 0,1")
    return ids


def run_local(jobs: list[Job], gpus: list[str | None], report: Report) -> None:
    """Run ``jobs`` on a pool of one worker per entry of ``gpus`` (``None``: a CPU worker)."""
    free: queue.Queue[str | None] = queue.Queue()
    for gpu in gpus:
        free.put(gpu)
    children = Children()

    def task(job: Job) -> Record:
        gpu = free.get()
        try:
            env = {} if gpu is None else {"CUDA_VISIBLE_DEVICES": gpu}
            return execute(job, env, None if gpu is None else "cuda:0", children)
        finally:
            free.put(gpu)

    pool = ThreadPoolExecutor(max_workers=len(gpus), thread_name_prefix="lgu-batch")
    try:
        for future in as_completed([pool.submit(task, job) for job in jobs]):
            report(future.result())
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        children.kill_all()
        raise
    pool.shutdown()


@contextmanager
def _sigterm_as_exit() -> Iterator[None]:
    """SIGTERM ends the batch like Ctrl-C: children are killed, records stay not-done."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise SystemExit(128 + signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@contextmanager
def _locked(layout: Layout) -> Iterator[None]:
    """Hold ``DIR/.status/batch.lock`` for the batch; a second batch on DIR is an error."""
    layout.status_dir.mkdir(parents=True, exist_ok=True)
    with (layout.status_dir / "batch.lock").open("a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            raise InputError(f"{layout.root} is in use by another lgu-recon batch (pid "
                             f"{f.read().strip() or '?'}); wait for it or choose another --out") from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        yield


# ---------------------------------------------------------------------------------------------
# summary


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_summary(path: Path, records: list[Record]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(SUMMARY_COLUMNS)
    for r in records:
        writer.writerow([_cell(getattr(r, c)) for c in SUMMARY_COLUMNS])
    write_text_atomic(path, buf.getvalue())


def format_summary(records: list[Record]) -> str:
    """A plain-text table: name, state, time, frames, keyframes, ATE, reason."""
    rows = [("name", "state", "time", "frames", "keyframes", "ATE", "reason")]
    for r in records:
        rows.append((r.name, r.state, "" if r.seconds is None else f"{r.seconds:.1f} s",
                     _cell(r.frames), _cell(r.keyframes),
                     "" if r.ate_rmse is None else f"{r.ate_rmse:.4f} ({r.ate_align})", r.reason))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)) + "  " + row[-1] for row in rows]
    return "\n".join(line.rstrip() for line in lines)


def _counts(records: list[Record]) -> str:
    states = [r.state for r in records]
    return ", ".join(f"{states.count(s)} {s}" for s in ("done", "failed", "skipped"))


# ---------------------------------------------------------------------------------------------
# the batch


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def _check_options(opts: BatchOptions) -> None:
    if opts.gpus is not None and opts.workers is not None:
        raise InputError("--workers and --gpus exclusive: --gpus starts one worker per listed GPU "
                         "(list an id twice for two workers on it)")
    if opts.ray_address is not None and opts.gpus is not None:
        raise InputError("--gpus is for local runs; with --ray, ask for GPUs per task with --task-gpus")
    ray_only = (opts.task_cpus, opts.task_gpus, opts.task_memory_mb)
    if opts.ray_address is None and any(v is not None for v in ray_only):
        raise InputError("--task-cpus, --task-gpus and --task-memory-mb need --ray ADDRESS")
    if opts.workers is not None and opts.workers < 1:
        raise InputError(f"--workers {opts.workers}: need at least 1")


def _threads(opts: BatchOptions, workers: int) -> int:
    if opts.threads is not None:
        return opts.threads
    if opts.ray_address is not None:
        return max(1, int(opts.task_cpus or 1))
    return max(1, _cpu_count() // workers)


def _dispatch(jobs: list[Job], opts: BatchOptions, gpus: list[str | None], report: Report) -> None:
    if opts.ray_address is None:
        run_local(jobs, gpus, report)
        return
    from .ray_backend import TaskResources, run_ray

    resources = TaskResources(cpus=opts.task_cpus or 1.0, gpus=opts.task_gpus or 0.0,
                              memory_mb=opts.task_memory_mb)
    run_ray(jobs, opts.ray_address, resources, report, local_cpus=opts.workers, quiet=opts.quiet)


def run_batch(opts: BatchOptions, echo: Callable[[str], None] = click.echo) -> int:
    """Run the batch; returns the exit code (0 all done or skipped, 1 any failed).

    Raises:
        ManifestError: every manifest problem, before any sequence runs.
        InputError: bad options, or the batch folder is in use.
    """
    _check_options(opts)
    layout = Layout(Path(opts.out).expanduser().resolve())
    entries = load_manifest(opts.manifest, BatchDefaults(opts.pipeline, opts.config), exclude=(layout.root,))
    problems = output_problems(entries, layout)
    if problems:
        raise ManifestError(problems)
    gpus: list[str | None] = parse_gpus(opts.gpus) if opts.gpus else [None] * (opts.workers or 1)
    with _locked(layout), _sigterm_as_exit():
        jobs = plan(entries, opts, layout, _threads(opts, len(gpus)))
        records = _run_jobs(jobs, opts, gpus)
        write_summary(layout.root / "summary.csv", records)
    if not opts.quiet:
        echo(format_summary(records))
        echo(f"{len(records)} sequences: {_counts(records)} -> {layout.root / 'summary.csv'}")
    return 1 if any(r.state == "failed" for r in records) else 0


def _run_jobs(jobs: list[Job], opts: BatchOptions, gpus: list[str | None]) -> list[Record]:
    """Skip the done jobs, run the rest; the records in manifest order."""
    results: dict[str, Record] = {}
    todo = []
    for job in jobs:
        old = read_record(job.status)
        if not opts.force and is_done(job, old):
            results[job.name] = dataclasses.replace(old, state="skipped",
                                                    reason="finished earlier; --force redoes it")
        else:
            todo.append(job)
    with tqdm(total=len(jobs), initial=len(results), unit="seq", desc="batch", disable=opts.quiet,
              file=sys.stderr, dynamic_ncols=True) as bar:
        def report(record: Record) -> None:  # its status file is written already
            results[record.name] = record
            if record.state == "failed" and not opts.quiet:
                bar.write(f"{record.name}: failed: {record.reason}", file=sys.stderr)
            bar.set_postfix_str(_counts(list(results.values())))
            bar.update()

        _dispatch(todo, opts, gpus, report)
    return [results[j.name] for j in jobs]
