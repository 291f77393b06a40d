"""Typed configuration: defaults here, documented in ``config.yaml``; presets and overrides merge in.

Precedence, lowest first: the dataclass defaults (mirrored, with comments, by the top-level
``config.yaml``), a pipeline preset (``--pipeline NAME`` -> ``pipelines/NAME.yaml``), a user file
(``--config FILE``), then CLI flags.  Every layer is a partial nested mapping; unknown keys and
wrongly typed values are errors that name the file and the key.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError
from .matchers.classical import ClassicalOptions
from .matchers.network import NetworkMatcherOptions
from .recon.maps import MapsOptions


@dataclass
class InputConfig:
    stride: int = 1
    start: int = 0
    end: int | None = None
    image_size: list[int] | None = None
    target_area: int = 384 * 512
    depth_scale: float = 5000.0
    mono: bool = False


@dataclass
class MatcherConfig:
    name: str = "classical"
    weights: str | None = None
    classical: ClassicalOptions = field(default_factory=ClassicalOptions)
    network: NetworkMatcherOptions = field(default_factory=NetworkMatcherOptions)


@dataclass
class TrackingConfig:
    warmup: int = 8
    filter_thresh: float = 2.4
    keyframe_thresh: float = 4.0
    frontend_thresh: float = 16.0
    frontend_window: int = 25
    frontend_radius: int = 2
    frontend_nms: int = 1
    max_age: int = 25
    max_factors: int = 48
    beta: float = 0.3
    init_iters: int = 8
    iters1: int = 4
    iters2: int = 2
    motion_model: str = "constant_velocity"
    huber: float | None = 1.0


@dataclass
class BackendConfig:
    enabled: bool = True
    thresh: float = 22.0
    radius: int = 2
    nms: int = 3
    steps: int = 12
    factors_per_frame: int = 16


@dataclass
class FillerConfig:
    iters: int = 6


@dataclass
class OutputConfig:
    plots: bool = True


@dataclass
class Config:
    input: InputConfig = field(default_factory=InputConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    filler: FillerConfig = field(default_factory=FillerConfig)
    maps: MapsOptions = field(default_factory=MapsOptions)
    output: OutputConfig = field(default_factory=OutputConfig)
    device: str = "cpu"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _check_value(value: Any, tp: Any, where: str) -> Any:
    """Validate ``value`` against the annotation ``tp``; ints are accepted for floats."""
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
    return dataclasses.replace(obj, **changes)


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
    """Names of the shipped pipeline presets (``pipelines/*.yaml``)."""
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
    except ValueError as e:
        raise InputError(f"{config_file or pipeline or 'command line'}: {e}") from None
    return cfg
