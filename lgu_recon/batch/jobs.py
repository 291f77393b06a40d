"""Jobs of a batch: one sequence each, its files in the batch folder, its status record, and
running it in a child process (locally or inside a Ray task); both backends
(:mod:`lgu_recon.batch.runner`, :mod:`lgu_recon.batch.ray_backend`) build on this module."""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import platform
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..io.atomic import write_text_atomic

CHILD = ("-m", "lgu_recon.cli")
"""How a sequence runs: ``sys.executable -m lgu_recon.cli INPUT --out ...``."""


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



Report = Callable[[Record], None]
"""Where a backend hands each record once its job has finished (and its status file is written)."""


# ---------------------------------------------------------------------------------------------
# status records


def now() -> str:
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


def job_record(job: Job, state: str, **values: Any) -> Record:
    return Record(name=job.name, state=state, input=str(job.input), out=str(job.out),
                  log=str(job.log), fingerprint=job.fingerprint, **values)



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
    """Run ``job`` in a child process; writes ``running`` first and the final record last.

    The final record is on disk before this returns, so before the worker that ran it takes its
    next job: a batch killed at any moment never has a finished sequence still saying ``running``
    (a backend's report comes later, from another thread).  ``env`` is added to the child's
    environment (e.g. ``CUDA_VISIBLE_DEVICES``); ``device`` becomes its ``--device``.  Never
    raises for a failing sequence: the record says ``failed``.
    """
    clean_leftovers(job.out)
    job.log.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, *CHILD, *job.args, *(("--device", device) if device else ())]
    record = job_record(job, "running", started=now(), host=platform.node(), device=device or "cpu")
    write_record(job.status, record)
    t0 = time.monotonic()
    try:
        code, timed_out, record.pid = _run_child(command, job, env or {}, children, record)
    except OSError as e:
        code, timed_out = 127, False
        _append(job.log, f"could not start {command[0]}: {e}")
    record = finish(job, record, code, timed_out)
    record.seconds = round(time.monotonic() - t0, 3)
    record.finished = now()
    write_record(job.status, record)
    return record


def _append(log: Path, line: str) -> None:
    with log.open("a") as f:
        f.write(f"error: {line}\n")


def _run_child(command: list[str], job: Job, env: dict[str, str], children: Children | None,
               record: Record) -> tuple[int, bool, int]:
    """``(exit code, timed out, pid)`` of ``command`` with its output in ``job.log``."""
    with job.log.open("w") as log:
        extra = "".join(f"{k}={v} " for k, v in env.items())
        log.write(f"# lgu-recon batch {now()} on {platform.node()}: {extra}{' '.join(command)}\n")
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
