"""Loading the configuration: the dataclass defaults (:mod:`lgu_recon.config.options`, documented in
``config.yaml``), then presets, user files and overrides merged in with checks.

Precedence, lowest first: the dataclass defaults (mirrored, with comments, by the top-level
``config.yaml``), a pipeline preset (``--pipeline NAME`` -> ``lgu_recon/presets/NAME.yaml``), a user file
(``--config FILE``), then CLI flags.  Every layer is a partial nested mapping; unknown keys and
wrongly typed values are errors that name the file and the key.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from ..errors import InputError
from .options import Config


NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")
"""A float in exponent notation that YAML 1.1 (PyYAML) reads as a string unless it has a dot:
``1e-4``."""


def _check_value(value: Any, tp: Any, where: str) -> Any:
    """Validate ``value`` against the annotation ``tp``; ints, and exponent-notation strings
    (:data:`NUMBER`), are accepted for floats."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_value(value, a, where)
            except InputError as e:
                errors.append(e)
        raise errors[0]
    if origin is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise InputError(f"{where}: expected a list, got {value!r}")
        return [_check_value(v, item, where) for v in value]
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if tp is float and isinstance(value, str) and NUMBER.fullmatch(value.strip()):
        return float(value)
    if tp in (int, float, str, bool) and (not isinstance(value, tp) or (tp is int and isinstance(value, bool))):
        raise InputError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def merge(obj: Any, updates: dict[str, Any], source: str, prefix: str = "") -> Any:
    """A copy of dataclass ``obj`` with the nested mapping ``updates`` applied."""
    if not isinstance(updates, dict):
        raise InputError(f"{source}: '{prefix or 'top level'}' must be a mapping, got {updates!r}")
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in updates.items():
        where = f"{source}: {prefix}{key}"
        if key not in names:
            raise InputError(f"{where}: unknown setting (known: {', '.join(sorted(names))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            changes[key] = merge(current, value, source, f"{prefix}{key}.")
        else:
            changes[key] = _check_value(value, hints[key], where)
    try:
        return dataclasses.replace(obj, **changes)
    except ValueError as e:  # a dataclass's own check of its values (``__post_init__``)
        raise InputError(f"{source}: {prefix.rstrip('.') or 'top level'}: {e}") from None


def read_yaml(path: Path) -> dict[str, Any]:
    """A YAML mapping from ``path`` (empty file -> ``{}``), with errors naming the file."""
    if not path.is_file():
        raise InputError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a mapping of settings at the top level")
    return data


def preset_names() -> list[str]:
    """Names of the shipped pipeline presets (``lgu_recon/presets/*.yaml``)."""
    files = resources.files("lgu_recon.presets").iterdir()
    return sorted(p.name[:-5] for p in files if p.name.endswith(".yaml"))


def preset_path(name: str) -> Path:
    path = Path(str(resources.files("lgu_recon.presets").joinpath(f"{name}.yaml")))
    if not path.is_file():
        raise InputError(f"unknown pipeline preset {name!r}; choose one of: {', '.join(preset_names())}")
    return path


def load_config(pipeline: str | None = None, config_file: Path | None = None,
                overrides: dict[str, Any] | None = None) -> Config:
    """Defaults, then the preset, then the user file, then CLI ``overrides`` (nested mapping)."""
    cfg = Config()
    if pipeline:
        path = preset_path(pipeline)
        cfg = merge(cfg, read_yaml(path), str(path))
    if config_file is not None:
        cfg = merge(cfg, read_yaml(Path(config_file)), str(config_file))
    if overrides:
        cfg = merge(cfg, overrides, "command line")
    try:
        cfg.maps.check()
        cfg.calibration.check()
    except ValueError as e:
        raise InputError(f"{config_file or pipeline or 'command line'}: {e}") from None
    return cfg
