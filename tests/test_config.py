"""Config: config.yaml documents exactly the defaults; presets and overrides merge with checks."""

from pathlib import Path

import pytest
import yaml

from lgu_recon.config import Config, load_config, merge, preset_names
from lgu_recon.errors import InputError

ROOT = Path(__file__).resolve().parents[1]


def test_config_yaml_is_the_defaults():
    documented = yaml.safe_load((ROOT / "config.yaml").read_text())
    assert documented == Config().to_dict()


def test_every_preset_loads():
    assert "kitti" in preset_names()
    for name in preset_names():
        assert isinstance(load_config(name), Config)


def test_precedence(tmp_path):
    user = tmp_path / "user.yaml"
    user.write_text("tracking:\n  warmup: 5\n  keyframe_thresh: 2\n")
    cfg = load_config("kitti", user, {"tracking": {"warmup": 6}})
    assert cfg.tracking.warmup == 6  # CLI beats the file
    assert cfg.tracking.keyframe_thresh == 2.0 and isinstance(cfg.tracking.keyframe_thresh, float)
    assert cfg.input.target_area == 196608
    user.write_text("sparse:\n  function_tolerance: 1e-5\n")  # a string to PyYAML: no dot
    assert load_config(None, user).sparse.function_tolerance == 1e-5


def test_unknown_key_and_bad_type_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("tracking:\n  warmpu: 5\n")
    with pytest.raises(InputError, match=r"bad.yaml: tracking.warmpu: unknown setting"):
        load_config(None, bad)
    bad.write_text("sparse:\n  function_tolerance: 1e-5x\n")
    with pytest.raises(InputError, match=r"bad.yaml: sparse.function_tolerance: expected float, got '1e-5x'"):
        load_config(None, bad)
    bad.write_text("tracking:\n  warmup: many\n")
    with pytest.raises(InputError, match=r"bad.yaml: tracking.warmup: expected int"):
        load_config(None, bad)
    bad.write_text("calibration:\n  intrinsics: sometimes\n")
    with pytest.raises(InputError, match=r"bad.yaml.*calibration.intrinsics = 'sometimes'; use one "
                                         r"of auto, fixed, refine"):
        load_config(None, bad)
    bad.write_text("matcher:\n  classical:\n    remeasure: sometimes\n")
    with pytest.raises(InputError, match=r"bad.yaml: matcher.classical: classical remeasure must "
                                         r"be 'auto' or grid pixels; got 'sometimes'"):
        load_config(None, bad)
    bad.write_text("calibration:\n  fov_range: [60, 200]\n")
    with pytest.raises(InputError, match=r"bad.yaml.*fov_range = \[60.0, 200.0\]: two fields"):
        load_config(None, bad)
    with pytest.raises(InputError, match="unknown pipeline preset 'nope'"):
        load_config("nope")
    with pytest.raises(InputError, match="config file not found"):
        load_config(None, tmp_path / "missing.yaml")


def test_nested_dataclass_merge():
    cfg = merge(Config(), {"matcher": {"classical": {"preset": "fast"}}}, "test")
    assert cfg.matcher.classical.preset == "fast"
    assert Config().matcher.classical.preset == "medium"


def test_the_input_kind_is_the_one_found_unless_set():
    assert Config().input.kind_of("photos") == "photos"
    assert merge(Config(), {"input": {"kind": "video"}}, "test").input.kind_of("photos") == "video"
