"""scripts/gpu_check.py's autocast comparison, run on the CPU with bfloat16 (the GPU check runs it
with float16): it measures a real difference, and a small one."""

import importlib.util
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "gpu_check.py"


def test_autocast_error_measures_the_reduced_precision_run():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    gpu_check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gpu_check)
    e = gpu_check.autocast_error("cpu", "lgu", None, torch.bfloat16, size=(128, 160))
    # measured (random weights, seed 0): targets 0.0191 max / 0.00531 mean grid px, confidences
    # 0.00255 / 0.00068; zero would mean autocast changed nothing
    assert 0 < e["target_mean_px"] < 0.0080 and e["target_max_px"] < 0.029
    assert 0 < e["weight_mean"] < 0.0010 and e["weight_max"] < 0.0039
