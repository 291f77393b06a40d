"""Planning a batch: manifest entries and the batch's options -> the jobs to run."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import yaml

from ..config.options import BatchOptions
from ..io.atomic import write_text_atomic
from .jobs import Job, Layout
from .manifest import BatchDefaults, Entry, entry_settings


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
