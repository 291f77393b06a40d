"""Batch manifests: which sequences to run, with which settings, into which output name.

Three forms, all giving a list of :class:`Entry`:

* **YAML**: a list of entries, or a mapping ``{defaults: {...}, sequences: [...]}``.  An entry
  is a mapping with ``input`` (required) and optional ``name``, ``calib``, ``depth``,
  ``groundtruth``, ``pipeline``, ``config`` (a YAML settings file) and ``overrides`` (a nested
  settings mapping, like ``config.yaml``), or a bare string (the input).  ``defaults`` may set
  ``pipeline`` and ``overrides`` for every entry.
* **CSV**: a header row naming columns among the entry keys above (``input`` required);
  ``overrides`` holds ``key.sub=value`` pairs separated by ``;`` or spaces, each value read as
  YAML (``tracking.warmup=4; input.image_size=[120,160]``).  Rows whose first cell starts with
  ``#`` and blank rows are skipped.
* **a folder**: every non-hidden subfolder is a sequence, named after the subfolder.

Relative paths (input, calib, depth, groundtruth, config and the ``matcher.weights`` override)
resolve against the manifest's folder.  The output name defaults to the input's name (without
a video's suffix).  Every problem of every entry -- unreadable manifest, missing path, unknown
preset, duplicate name, bad setting -- is collected and raised at once as a
:class:`ManifestError`, one line each, naming the manifest and the entry.
"""

from __future__ import annotations

import copy
import csv
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..config import load_config, preset_names, read_yaml
from ..errors import InputError

ENTRY_KEYS = ("input", "name", "calib", "depth", "groundtruth", "pipeline", "config", "overrides")
PATH_KEYS = ("input", "calib", "depth", "groundtruth", "config")
RESERVED_NAMES = ("logs", "summary.csv")
"""Names the batch folder uses itself (besides hidden ones)."""


class ManifestError(InputError):
    """Every problem found in a manifest, one line each in :attr:`problems`."""

    def __init__(self, problems: list[str]):
        super().__init__("; ".join(problems))
        self.problems = list(problems)


@dataclass(frozen=True)
class Entry:
    """One sequence of a batch, paths absolute, settings merged (not yet validated)."""

    name: str
    input: Path
    where: str
    calib: Path | None = None
    depth: Path | None = None
    groundtruth: Path | None = None
    pipeline: str | None = None
    config: Path | None = None
    overrides: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class BatchDefaults:
    """Batch-wide settings under every entry: ``--pipeline`` and ``--config`` of the command."""

    pipeline: str | None = None
    config: Path | None = None


# ---------------------------------------------------------------------------------------------
# settings helpers


def deep_merge(base: dict[str, Any], updates: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``base`` with the nested mapping ``updates`` applied on top."""
    out = copy.deepcopy(base)
    for key, value in updates.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _leaves(mapping: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...], Any]]:
    """``(key path, value)`` of every non-mapping value in a nested mapping."""
    out = []
    for key, value in mapping.items():
        if isinstance(value, dict) and value:
            out.extend(_leaves(value, (*prefix, str(key))))
        else:
            out.append(((*prefix, str(key)), value))
    return out


def _nest(path: tuple[str, ...], value: Any) -> dict[str, Any]:
    """``("a", "b"), 1`` -> ``{"a": {"b": 1}}``."""
    out: Any = value
    for key in reversed(path):
        out = {key: out}
    return out


def parse_pairs(text: str) -> dict[str, Any]:
    """``"tracking.warmup=4; input.end=20"`` -> nested mapping; values are read as YAML."""
    out: dict[str, Any] = {}
    for pair in (p for p in re.split(r"[;\s]+", text.strip()) if p):
        key, sep, raw = pair.partition("=")
        if not sep or not key or any(not part for part in key.split(".")):
            raise InputError(f"override {pair!r} is not key.sub=value")
        try:
            value = yaml.safe_load(raw) if raw else None
        except yaml.YAMLError:
            raise InputError(f"override {pair!r}: value is not valid YAML") from None
        out = deep_merge(out, _nest(tuple(key.split(".")), value))
    return out


def _resolve(base: Path, value: Any, key: str) -> Path:
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{key} must be a path, got {value!r}")
    path = Path(value).expanduser()
    return path if path.is_absolute() else (base / path).resolve()


def _resolve_weights(base: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """``matcher.weights`` made absolute against the manifest's folder."""
    matcher = overrides.get("matcher")
    weights = matcher.get("weights") if isinstance(matcher, dict) else None
    if not isinstance(weights, str) or Path(weights).expanduser().is_absolute():
        return overrides
    return deep_merge(overrides, {"matcher": {"weights": str((base / weights).resolve())}})


# ---------------------------------------------------------------------------------------------
# reading the three forms into raw entries: (where, mapping)


def _raw_yaml(path: Path) -> tuple[dict[str, Any], list[tuple[str, Any]]]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ManifestError([f"{path}: not valid YAML ({str(e).splitlines()[0]})"]) from None
    defaults: Any = {}
    if isinstance(data, dict):
        unknown = sorted(set(data) - {"defaults", "sequences"})
        if unknown or "sequences" not in data:
            raise ManifestError([f"{path}: expected a list of entries or a mapping with 'sequences' "
                                 f"(and optional 'defaults'), got keys {', '.join(map(str, data))}"])
        defaults, data = data.get("defaults") or {}, data["sequences"]
    if not isinstance(data, list) or not data:
        raise ManifestError([f"{path}: no sequences; list at least one entry with an 'input'"])
    if not isinstance(defaults, dict) or set(defaults) - {"pipeline", "overrides"}:
        raise ManifestError([f"{path}: defaults may only set 'pipeline' and 'overrides'"])
    return defaults, [(f"{path}: entry {i}", item) for i, item in enumerate(data, start=1)]


def _raw_csv(path: Path) -> list[tuple[str, Any]]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    rows = [(n, r) for n, r in enumerate(rows, start=1)
            if any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise ManifestError([f"{path}: empty; the first row names the columns, e.g. input,name,pipeline"])
    header = [c.strip() for c in rows[0][1]]
    unknown = [c for c in header if c not in ENTRY_KEYS]
    if unknown or "input" not in header or len(set(header)) != len(header):
        raise ManifestError([f"{path}: line {rows[0][0]}: bad header {','.join(header)}; columns are "
                             f"{', '.join(ENTRY_KEYS)} (input required, each once)"])
    out = []
    for lineno, row in rows[1:]:
        where = f"{path}: line {lineno}"
        if len(row) > len(header):
            out.append((where, f"{len(row)} cells but the header has {len(header)} columns "
                        "(quote a cell that holds a comma)"))
            continue
        out.append((where, {k: v.strip() for k, v in zip(header, row) if v.strip()}))
    if not out:
        raise ManifestError([f"{path}: no sequences below the header row"])
    return out


def _raw_folder(path: Path, exclude: tuple[Path, ...]) -> list[tuple[str, Any]]:
    subs = sorted(p for p in path.iterdir()
                  if p.is_dir() and not p.name.startswith(".") and p.resolve() not in exclude)
    if not subs:
        raise ManifestError([f"{path}: no sequence folders inside; put one folder per sequence there "
                             "or pass a YAML/CSV manifest"])
    return [(str(p), {"input": str(p), "name": p.name}) for p in subs]


# ---------------------------------------------------------------------------------------------
# one entry: raw mapping -> Entry, then validation


def _entry(where: str, raw: Any, base: Path, defaults: dict[str, Any], from_csv: bool) -> Entry:
    if isinstance(raw, str) and not from_csv:
        raw = {"input": raw}
    if isinstance(raw, str):
        raise InputError(raw)
    if not isinstance(raw, dict):
        raise InputError(f"expected a mapping with 'input' or a path, got {raw!r}")
    unknown = sorted(str(k) for k in raw if k not in ENTRY_KEYS)
    if unknown:
        raise InputError(f"unknown key {', '.join(unknown)} (known: {', '.join(ENTRY_KEYS)})")
    if "input" not in raw:
        raise InputError("no 'input' path")
    paths = {k: _resolve(base, raw[k], k) for k in PATH_KEYS if raw.get(k) is not None}
    overrides = raw.get("overrides") or {}
    if from_csv and isinstance(overrides, str):
        overrides = parse_pairs(overrides)
    if not isinstance(overrides, dict):
        raise InputError(f"overrides must be a mapping of settings, got {overrides!r}")
    overrides = _resolve_weights(base, deep_merge(defaults.get("overrides") or {}, overrides))
    name = raw.get("name")
    name = str(name) if name is not None else _default_name(paths["input"])
    pipeline = raw.get("pipeline", defaults.get("pipeline"))
    return Entry(name=name, where=where, pipeline=None if pipeline is None else str(pipeline),
                 overrides=overrides, **paths)


def _default_name(path: Path) -> str:
    """A video's name without its suffix; a folder's name."""
    return path.stem if path.is_file() else path.name


def _name_problem(name: str) -> str | None:
    if not name or name in (".", "..") or name.startswith("."):
        return f"output name {name!r} must not be empty or start with '.'"
    if "/" in name or "\\" in name or "\0" in name:
        return f"output name {name!r} must not contain a path separator"
    if name in RESERVED_NAMES:
        return f"output name {name!r} is used by the batch itself; choose another 'name'"
    return None


def _settings_problems(entry: Entry, batch: BatchDefaults) -> list[str]:
    """Every bad setting of the entry (each override key on its own), checked by load_config."""
    if entry.pipeline is not None and entry.pipeline not in preset_names():
        return [f"unknown pipeline preset {entry.pipeline!r}; choose one of: {', '.join(preset_names())}"]
    if entry.config is not None:
        try:
            load_config(None, entry.config)
        except InputError as e:
            return [f"config: {e}"]
    problems = []
    for path, value in _leaves(entry.overrides):
        try:
            load_config(None, None, _nest(path, value))
        except InputError as e:
            problems.append(f"overrides: {str(e).removeprefix('command line: ')}")
    if problems:
        return problems
    try:
        load_config(entry.pipeline, None, entry_settings(entry, batch))
    except InputError as e:
        return [str(e).removeprefix("command line: ")]
    return []


def entry_settings(entry: Entry, batch: BatchDefaults) -> dict[str, Any]:
    """The settings file a sequence runs with: batch --config < entry config < entry overrides."""
    settings: dict[str, Any] = {}
    for path in (batch.config, entry.config):
        if path is not None:
            settings = deep_merge(settings, read_yaml(Path(path)))
    return deep_merge(settings, entry.overrides)


def _path_problems(entry: Entry) -> list[str]:
    problems = []
    for key in ("input", "calib", "depth", "groundtruth", "config"):
        path = getattr(entry, key)
        if path is not None and not path.exists():
            problems.append(f"{key} not found: {path}")
    return problems


def validate(entry: Entry, batch: BatchDefaults, seen: dict[str, str]) -> list[str]:
    """One line per problem of ``entry``; ``seen`` maps the names so far to their entries."""
    lines = _path_problems(entry)
    bad_name = _name_problem(entry.name)
    if bad_name:
        lines.append(bad_name)
    elif entry.name in seen:
        lines.append(f"duplicate output name {entry.name!r} (also {seen[entry.name]}); "
                     "set a distinct 'name'")
    seen.setdefault(entry.name, entry.where)
    if entry.config is None or entry.config.is_file():
        lines.extend(_settings_problems(entry, batch))
    return [f"{entry.where} ({entry.name}): {line}" for line in lines]


def _batch_problems(batch: BatchDefaults) -> list[str]:
    problems = []
    if batch.pipeline is not None and batch.pipeline not in preset_names():
        problems.append(f"--pipeline: unknown preset {batch.pipeline!r}; "
                        f"choose one of: {', '.join(preset_names())}")
    if batch.config is not None:
        try:
            load_config(None, batch.config)
        except InputError as e:
            problems.append(f"--config: {e}")
    return problems


def load_manifest(path: Path, batch: BatchDefaults = BatchDefaults(),
                  exclude: tuple[Path, ...] = ()) -> list[Entry]:
    """The validated entries of the manifest ``path`` (YAML, CSV or a folder of sequences).

    ``exclude``: folders that are not sequences in the folder form (the batch's own output).

    Raises:
        ManifestError: every problem found, one line each.
    """
    path = Path(path).expanduser().resolve()
    problems = _batch_problems(batch)
    if problems:
        raise ManifestError(problems)
    defaults, raw = _read(path, exclude)
    base = path if path.is_dir() else path.parent
    defaults = {**defaults, "pipeline": defaults.get("pipeline", batch.pipeline)}
    entries: list[Entry] = []
    seen: dict[str, str] = {}
    for where, item in raw:
        try:
            entry = _entry(where, item, base, defaults, path.suffix.lower() == ".csv")
        except InputError as e:
            problems.append(f"{where}: {e}")
            continue
        problems.extend(validate(entry, batch, seen))
        entries.append(entry)
    if problems:
        raise ManifestError(problems)
    return entries


def _read(path: Path, exclude: tuple[Path, ...]) -> tuple[dict[str, Any], list[tuple[str, Any]]]:
    if path.is_dir():
        return {}, _raw_folder(path, exclude)
    if not path.is_file():
        raise ManifestError([f"manifest not found: {path}; pass a .yaml/.csv file or a folder of sequences"])
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return _raw_yaml(path)
    if suffix == ".csv":
        return {}, _raw_csv(path)
    raise ManifestError([f"{path}: unknown manifest type {suffix or '(no suffix)'}; use .yaml, .yml, .csv "
                         "or a folder of sequences"])
