"""One home for configuration: every option of a run (:mod:`.options`, documented in
``config.yaml``) and its loading from defaults, presets, user files and CLI flags (:mod:`.load`)."""

from .load import load_config, merge, preset_names, preset_path, read_yaml
from .options import (BackendConfig, BatchOptions, ClassicalOptions, Config, FillerConfig, InputConfig, MapsOptions,
                      MatcherConfig, NetworkMatcherOptions, OutputConfig, TrackingConfig, TsdfOptions)

__all__ = ["BackendConfig", "BatchOptions", "ClassicalOptions", "Config", "FillerConfig", "InputConfig", "MapsOptions",
           "MatcherConfig", "NetworkMatcherOptions", "OutputConfig", "TrackingConfig", "TsdfOptions",
           "load_config", "merge", "preset_names", "preset_path", "read_yaml"]
