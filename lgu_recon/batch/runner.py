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
import glob
import hashlib
import io
import json
import math
import os
import platform
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import click
import yaml
from tqdm import tqdm

from ..errors import InputError
from ..io.atomic import write_text_atomic
from .manifest import BatchDefaults, Entry, ManifestError, entry_settings, load_manifest

CHILD = ("-m", "lgu_recon.cli")
"""How a sequence runs: ``sys.executable -m lgu_recon.cli INPUT --out ...``."""

SUMMARY_COLUMNS = ("name", "state", "reason", "seconds", "frames", "keyframes", "ate_rmse",
                   "ate_align", "peak_memory_mb", "started", "finished", "log", "out")


@dataclass(frozen=True)
class BatchOptions:
    """What ``lgu-recon batch`` was asked to do (the command's options)."""

    manifest: Path
    out: Path
    workers: int | None = None
    gpus: str | None = None
    threads: int | None = None
    timeout: float | None = None
    force: bool = False
    quiet: bool = False
    pipeline: str | None = None
    config: Path | None = None
    flags: tuple[str, ...] = ()
    ray_address: str | None = None
    task_cpus: float | None = None
    task_gpus: float | None = None
    task_memory_mb: float | None = None


@dataclass(frozen=True)
class Layout:
    """Where the batch folder keeps each sequence's files."""

    root: Path

    @property
    def status_dir(self) -> Path:
        return self.root / ".status"

    @property
    def log_dir(self) -> Path:
        return self.root / "logs"

    def out(self, name: str) -> Path:
        return self.root / name

    def log(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def status(self, name: str) -> Path:
        return self.status_dir / f"{name}.json"

    def settings(self, name: str) -> Path:
        return self.status_dir / f"{name}.settings.yaml"


@dataclass(frozen=True)
class Job:
    """One sequence to run: the child's arguments (after ``python -m lgu_recon.cli``) and files."""

    name: str
    input: Path
    out: Path
    args: tuple[str, ...]
    log: Path
    status: Path
    groundtruth: Path | None
    fingerprint: str
    threads: int
    timeout: float | None


@dataclass
class Record:
    """A sequence's status (``DIR/.status/NAME.json``) and its row of the summary."""

    name: str
    state: str
    reason: str = ""
    seconds: float | None = None
    frames: int | None = None
    keyframes: int | None = None
    ate_rmse: float | None = None
    ate_align: str | None = None
    peak_memory_mb: float | None = None
    started: str | None = None
    finished: str | None = None
    exit_code: int | None = None
    pid: int | None = None
    host: str | None = None
    device: str | None = None
    input: str = ""
    out: str = ""
    log: str = ""
    fingerprint: str = ""


# ---------------------------------------------------------------------------------------------
# status records


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def write_record(path: Path, record: Record) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(dataclasses.asdict(record), indent=2) + "\n")


def read_record(path: Path) -> Record | None:
    """The record at ``path``, or ``None`` when it is missing or unreadable."""
    try:
        data = json.loads(path.read_text())
        known = {f.name for f in dataclasses.fields(Record)}
        return Record(**{k: v for k, v in data.items() if k in known})
    except (OSError, ValueError, TypeError):
        return None


def is_done(job: Job, record: Record | None) -> bool:
    """Finished earlier with the same settings, and its output is still there."""
    return (record is not None and record.state == "done" and record.fingerprint == job.fingerprint
            and (job.out / "report.json").is_file())


def _job_record(job: Job, state: str, **values: Any) -> Record:
    return Record(name=job.name, state=state, input=str(job.input), out=str(job.out),
                  log=str(job.log), fingerprint=job.fingerprint, **values)


# ---------------------------------------------------------------------------------------------
# planning: entries -> jobs


def run_flags(**values: Any) -> tuple[str, ...]:
    """Run-command flags from option values: ``end=12, no_maps=True`` -> ``--end 12 --no-maps``.

    ``None`` and ``False`` are left out; paths are made absolute.
    """
    flags: list[str] = []
    for key, value in values.items():
        if value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        if value is True:
            flags.append(flag)
        else:
            flags.extend([flag, str(Path(value).resolve()) if isinstance(value, Path) else str(value)])
    return tuple(flags)


def _child_args(entry: Entry, out: Path, settings: Path | None, flags: tuple[str, ...]) -> tuple[str, ...]:
    args = [str(entry.input), "--out", str(out), "--quiet", "--overwrite"]
    for flag, value in (("--pipeline", entry.pipeline), ("--calib", entry.calib),
                        ("--depth", entry.depth), ("--config", settings)):
        if value is not None:
            args.extend([flag, str(value)])
    return (*args, *flags)


def _groundtruth(entry: Entry) -> Path | None:
    if entry.groundtruth is not None:
        return entry.groundtruth
    gt = entry.input / "groundtruth.txt"
    return gt if entry.input.is_dir() and gt.is_file() else None


def _fingerprint(args: tuple[str, ...], settings: dict[str, Any]) -> str:
    text = json.dumps({"args": args, "settings": settings}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def plan(entries: list[Entry], opts: BatchOptions, layout: Layout, threads: int) -> list[Job]:
    """A :class:`Job` per entry; writes each entry's merged settings file."""
    jobs = []
    batch = BatchDefaults(opts.pipeline, opts.config)
    for e in entries:
        settings = entry_settings(e, batch)
        path = layout.settings(e.name) if settings else None
        if path is not None:
            write_text_atomic(path, yaml.safe_dump(settings, sort_keys=True))
        args = _child_args(e, layout.out(e.name), path, opts.flags)
        jobs.append(Job(name=e.name, input=e.input, out=layout.out(e.name), args=args,
                        log=layout.log(e.name), status=layout.status(e.name),
                        groundtruth=_groundtruth(e), fingerprint=_fingerprint(args, settings),
                        threads=threads, timeout=opts.timeout))
    return jobs


def output_problems(entries: list[Entry], layout: Layout) -> list[str]:
    """Outputs that would destroy an input or a folder this batch did not write."""
    problems = []
    for e in entries:
        out, source = layout.out(e.name).resolve(), e.input.resolve()
        if out == source or out in source.parents:
            problems.append(f"{e.where} ({e.name}): output {out} would replace the input; "
                            "choose another --out")
        elif out.exists() and not layout.status(e.name).is_file():
            problems.append(f"{e.where} ({e.name}): {out} exists and was not written by a batch "
                            "here; remove it or choose another --out")
    return problems


# ---------------------------------------------------------------------------------------------
# running one sequence (locally or inside a Ray task)


class Children:
    """The live child processes of a batch, so that an interrupted batch can end them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._procs: set[subprocess.Popen] = set()
        self._closed = False

    def add(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.add(proc)
            if self._closed:
                proc.kill()

    def discard(self, proc: subprocess.Popen) -> None:
        with self._lock:
            self._procs.discard(proc)

    def kill_all(self) -> None:
        with self._lock:
            self._closed = True
            for proc in self._procs:
                proc.kill()


def clean_leftovers(out: Path) -> None:
    """Remove what a run killed half-way leaves: its temp folders and an incomplete ``out``."""
    stem = glob.escape(str(out.parent / f".{out.name}"))
    for path in glob.glob(stem + ".partial-*") + glob.glob(stem + ".old-*"):
        shutil.rmtree(path, ignore_errors=True)
    if out.is_dir() and not (out / "report.json").is_file():
        shutil.rmtree(out, ignore_errors=True)


def _last_line(log: Path, prefix: str = "") -> str | None:
    """The last non-empty line of ``log`` (its last 64 KiB) starting with ``prefix``."""
    try:
        with log.open("rb") as f:
            f.seek(max(0, log.stat().st_size - 65536))
            lines = f.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return None
    hits = [ln.strip() for ln in lines if ln.strip() and ln.startswith(prefix) and not ln.startswith("# ")]
    return hits[-1] if hits else None


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def child_reason(log: Path, code: int, timeout: float | None, timed_out: bool) -> str:
    """One line saying why a child failed: its ``error:`` line, a signal, or its last line."""
    if timed_out:
        return f"timed out after {timeout:g} s"
    error = _last_line(log, "error: ")
    if error:
        return error.removeprefix("error: ")
    if code < 0:
        return f"killed by {_signal_name(-code)}" + (" (out of memory?)" if -code == signal.SIGKILL else "")
    last = _last_line(log)
    return f"{last} (exit code {code})" if last else f"exit code {code}"


def ate_of(out: Path, gt: Path, scale: str | None) -> tuple[float | None, str, str]:
    """``(ATE RMSE, alignment, problem)`` of ``out/trajectory.txt`` against ``gt``."""
    from ..eval.metrics import evaluate
    from ..io.trajectory import read_tum

    align = "se3" if scale == "metric" else "sim3"
    try:
        result = evaluate(read_tum(out / "trajectory.txt"), read_tum(gt), align,
                          est_name=str(out / "trajectory.txt"), ref_name=str(gt))
    except InputError as e:
        return None, align, f"ATE not computed: {e}"
    return (float(result.ate_rmse) if math.isfinite(result.ate_rmse) else None), align, ""


def finish(job: Job, record: Record, code: int, timed_out: bool) -> Record:
    """The record of a child that ended with ``code``: done only with exit 0 and report.json."""
    record.exit_code = code
    report_path = job.out / "report.json"
    if code != 0 or timed_out or not report_path.is_file():
        reason = child_reason(job.log, code, job.timeout, timed_out)
        if code == 0 and not timed_out:
            reason = f"exited with 0 but {report_path} is missing"
        return dataclasses.replace(record, state="failed", reason=reason)
    try:
        report = json.loads(report_path.read_text())
    except (OSError, ValueError) as e:
        return dataclasses.replace(record, state="failed", reason=f"{report_path} unreadable ({e})")
    record = dataclasses.replace(record, state="done", frames=report.get("frames"),
                                 keyframes=report.get("keyframes"),
                                 peak_memory_mb=report.get("peak_memory_mb"))
    if job.groundtruth is not None:
        record.ate_rmse, record.ate_align, record.reason = ate_of(job.out, job.groundtruth,
                                                                  report.get("scale"))
    return record


def _child_env(job: Job, env: dict[str, str]) -> dict[str, str]:
    threads = str(job.threads)
    return {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, **env}


def execute(job: Job, env: dict[str, str] | None = None, device: str | None = None,
            children: Children | None = None) -> Record:
    """Run ``job`` in a child process and return its final record (writes ``running`` first).

    ``env`` is added to the child's environment (e.g. ``CUDA_VISIBLE_DEVICES``); ``device``
    becomes its ``--device``.  Never raises for a failing sequence: the record says ``failed``.
    """
    clean_leftovers(job.out)
    job.log.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, *CHILD, *job.args, *(("--device", device) if device else ())]
    record = _job_record(job, "running", started=_now(), host=platform.node(), device=device or "cpu")
    write_record(job.status, record)
    t0 = time.monotonic()
    try:
        code, timed_out, record.pid = _run_child(command, job, env or {}, children, record)
    except OSError as e:
        code, timed_out = 127, False
        _append(job.log, f"could not start {command[0]}: {e}")
    record = finish(job, record, code, timed_out)
    record.seconds = round(time.monotonic() - t0, 3)
    record.finished = _now()
    return record


def _append(log: Path, line: str) -> None:
    with log.open("a") as f:
        f.write(f"error: {line}\n")


def _run_child(command: list[str], job: Job, env: dict[str, str], children: Children | None,
               record: Record) -> tuple[int, bool, int]:
    """``(exit code, timed out, pid)`` of ``command`` with its output in ``job.log``."""
    with job.log.open("w") as log:
        extra = "".join(f"{k}={v} " for k, v in env.items())
        log.write(f"# lgu-recon batch {_now()} on {platform.node()}: {extra}{' '.join(command)}\n")
        log.flush()
        proc = subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                env=_child_env(job, env))
        if children is not None:
            children.add(proc)
        write_record(job.status, dataclasses.replace(record, pid=proc.pid))
        try:
            return proc.wait(timeout=job.timeout), False, proc.pid
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait(), True, proc.pid
        finally:
            if children is not None:
                children.discard(proc)


# ---------------------------------------------------------------------------------------------
# backends


Report = Callable[[Record], None]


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
        def report(record: Record) -> None:
            job = next(j for j in todo if j.name == record.name)
            write_record(job.status, record)
            results[record.name] = record
            if record.state == "failed" and not opts.quiet:
                bar.write(f"{record.name}: failed: {record.reason}", file=sys.stderr)
            bar.set_postfix_str(_counts(list(results.values())))
            bar.update()

        _dispatch(todo, opts, gpus, report)
    return [results[j.name] for j in jobs]

