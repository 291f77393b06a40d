"""The network matchers in the whole pipeline: a randomly initialised DROID / LGU network runs
end to end on the shipped example (a smoke run: outputs exist and are finite, not accuracy),
the weights command describes a checkpoint, and missing weights are a clear error."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from lgu_recon.cli import main
from lgu_recon.io.trajectory import read_tum
from lgu_recon.model.network import NetworkOptions, build_network

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "room"


def _weights(tmp_path: Path, variant: str) -> Path:
    torch.manual_seed(0)
    path = tmp_path / f"{variant}.pth"
    torch.save(build_network(NetworkOptions(variant=variant)).state_dict(), path)
    return path


@pytest.mark.parametrize("variant", ["droid", "lgu"])
def test_random_network_runs_end_to_end(tmp_path, variant):
    weights = _weights(tmp_path, variant)
    cfg = tmp_path / "every-frame.yaml"  # an untrained network sees no motion: keep every frame
    # nor can its confidence be judged: no frame is checked
    cfg.write_text("tracking:\n  filter_thresh: -1.0\n  keyframe_thresh: -1.0\n  min_confidence: 0.0\n")
    out = tmp_path / "out"
    r = CliRunner().invoke(main, [str(EXAMPLE), "--out", str(out), "--quiet", "--matcher", variant,
                                  "--weights", str(weights), "--end", "10", "--image-size", "128x96",
                                  "--config", str(cfg)],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    traj = read_tum(out / "trajectory.txt")
    assert len(traj) == 10 and np.isfinite(traj.poses).all()
    report = json.loads((out / "report.json").read_text())
    assert report["matcher"] == variant
    assert report["network"]["weights"] == str(weights) and report["network"]["layout"] == variant
    if variant == "lgu":  # a bare LGU file is LGU-SLAM's: run, and reported, under its code's rules
        assert report["network"]["semantics"] == "upstream" and report["network"]["lgu"]["border"] == "top_left"
    mem = report["matcher_memory"]
    assert mem["peak_edges"] > 0 and mem["edge_mb_volume"] > 0 and mem["volume_dtype"] == "float32"


def test_weights_command(tmp_path):
    r = CliRunner().invoke(main, ["weights", str(_weights(tmp_path, "lgu"))])
    assert r.exit_code == 0, r.output
    assert "layout:     lgu" in r.output and "semantics:  upstream for the 'lgu' matcher" in r.output
    bad = tmp_path / "bad.pth"
    bad.write_text("not a checkpoint")
    r = CliRunner().invoke(main, ["weights", str(bad)])
    assert r.exit_code == 2 and r.output.startswith("error: ") and "bad.pth" in r.output


def test_network_without_weights_is_a_clear_error(tmp_path):
    r = CliRunner().invoke(main, [str(EXAMPLE), "--out", str(tmp_path / "o"), "--matcher", "lgu"])
    assert r.exit_code == 2
    assert r.output.startswith("error: ") and "--weights" in r.output and "classical" in r.output
    assert not (tmp_path / "o").exists()
