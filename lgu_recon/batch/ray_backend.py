"""``lgu-recon batch --ray ADDRESS``: every sequence a Ray task (optional extra ``lgu-recon[ray]``).

Each task runs :func:`lgu_recon.batch.jobs.execute` on whichever node Ray picks, with the
task's CPU, GPU and memory resources; that starts the same child process as a local batch
(``python -m lgu_recon.cli ...``), so a crash or out-of-memory still stays in that sequence.
Each task writes its own final status record; the driver writes the summary, and the record of
a task that Ray itself loses (its worker or node died, Ray's memory monitor killed it): a
``failed`` row naming the Ray error.

Requirements on a real cluster: lgu-recon installed on every node, and the inputs and the
batch folder on a filesystem every node sees at the same paths.  ``ADDRESS`` is what
``ray.init`` takes: ``auto`` (the cluster this machine belongs to), ``ray://HOST:10001``, or
``local`` (start a Ray instance on this machine with ``--workers`` CPUs).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from .jobs import Job, Record, Report, execute, job_record, now, write_record


@dataclass(frozen=True)
class TaskResources:
    """What one sequence asks Ray for."""

    cpus: float = 1.0
    gpus: float = 0.0
    memory_mb: float | None = None

    def options(self) -> dict[str, Any]:
        opts: dict[str, Any] = {"num_cpus": self.cpus, "num_gpus": self.gpus, "max_retries": 1}
        if self.memory_mb is not None:
            opts["memory"] = int(self.memory_mb * 1024 * 1024)
        return opts


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise InputError("--ray needs Ray: pip install 'lgu-recon[ray]' (or pip install ray)") from None
    return ray


def _connect(ray: Any, address: str, local_cpus: int | None, quiet: bool) -> bool:
    """Connect to (or, for ``local``, start) Ray; True when this call did it."""
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"address": address, "log_to_driver": False,
                              "logging_level": logging.WARNING if quiet else logging.INFO}
    if address == "local":
        kwargs.update(num_cpus=local_cpus, include_dashboard=False)
    try:
        ray.init(**kwargs)
    except (ConnectionError, ValueError, RuntimeError) as e:
        raise InputError(f"--ray {address}: cannot connect ({str(e).splitlines()[0]}); "
                         "check the address, or use --ray local") from None
    return True


def _lost(job: Job, error: BaseException) -> Record:
    """The ``failed`` record, written, of a task Ray lost before it could write its own."""
    first = (str(error).strip().splitlines() or [""])[0]
    record = job_record(job, "failed", reason=f"ray: {type(error).__name__}: {first}".rstrip(": "),
                        finished=now())
    write_record(job.status, record)
    return record


def run_ray(jobs: list[Job], address: str, resources: TaskResources, report: Report,
            local_cpus: int | None = None, quiet: bool = False) -> None:
    """Run ``jobs`` as Ray tasks; ``report`` gets each final record as it arrives."""
    ray = _import_ray()
    started = _connect(ray, address, local_cpus, quiet)
    device = "cuda:0" if resources.gpus > 0 else None
    task = ray.remote(execute).options(**resources.options())
    pending: dict[Any, Job] = {}
    try:
        pending = {task.remote(job, {}, device): job for job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    record = ray.get(ref)
                except Exception as e:  # the task itself was lost, not the sequence failing
                    record = _lost(job, e)
                report(record)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
