"""One home for configuration, every option dataclass of the package: a run's (:mod:`.options`,
documented in ``config.yaml``, with the solver, upsampling and batch options), the networks'
(:mod:`.model`), training's (:mod:`.train`), and the loading of a run's from defaults, presets,
user files and CLI flags (:mod:`.load`)."""

from .load import load_config, merge, preset_names, preset_path, read_yaml
from .options import (BackendConfig, BatchOptions, ClassicalOptions, Config, FillerConfig, InputConfig, MapsOptions,
                      MatcherConfig, NetworkMatcherOptions, OutputConfig, SensorOptions, TrackingConfig)

__all__ = ["BackendConfig", "BatchOptions", "ClassicalOptions", "Config", "FillerConfig", "InputConfig", "MapsOptions",
           "MatcherConfig", "NetworkMatcherOptions", "OutputConfig", "SensorOptions", "TrackingConfig",
           "load_config", "merge", "preset_names", "preset_path", "read_yaml"]
