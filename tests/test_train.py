"""``lgu-recon train``: outputs, resume, --init from droid.pth, checkpoints that the run loads,
bad input, and the proof that a short run on synthetic clips improves held-out clips."""

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from lgu_recon.cli import main
from lgu_recon.io.trajectory import read_tum
from lgu_recon.model.checkpoints import detect_layout, load_checkpoint, load_network, resolve_semantics
from lgu_recon.model.network import NetworkOptions, build_network
from lgu_recon.config.model import LGUOptions
from lgu_recon.train.data import SyntheticSource, normalize_scale, sample_clip
from lgu_recon.train.trainer import build_model, evaluate, load_train_config

ROOT = Path(__file__).resolve().parents[1]
CPU_CONFIG = ROOT / "examples" / "train-cpu.yaml"
EXAMPLE = ROOT / "examples" / "room"


def _train(out, *extra):
    return CliRunner().invoke(main, ["train", "--data", "synthetic", "--out", str(out), "--config",
                                     str(CPU_CONFIG), "--quiet", "--device", "cpu", *extra],
                              catch_exceptions=False)


def _rows(out):
    with open(out / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def test_train_writes_checkpoints_and_resumes(tmp_path):
    out = tmp_path / "ckpt"
    r = _train(out, "--steps", "2", "--checkpoint-every", "1")
    assert r.exit_code == 0, r.output
    assert {p.name for p in out.iterdir()} == {"lgu_000001.pth", "lgu_000001.json", "lgu_000002.pth",
                                               "lgu_000002.json", "state.pt", "log.csv", "loss.png"}
    rows = _rows(out)
    assert [int(r["step"]) for r in rows] == [1, 2]
    assert all(np.isfinite(float(r[k])) for r in rows for k in ("loss", "pose", "flow", "self", "epe"))
    sd = load_checkpoint(out / "lgu_000002.pth")
    assert detect_layout(sd) == "lgu" and not any(k.startswith("module.") for k in sd)

    r = _train(out, "--steps", "3")  # an existing run is never overwritten silently
    assert r.exit_code == 2 and "not empty" in r.output and "--resume" in r.output
    r = _train(out, "--steps", "3", "--resume")
    assert r.exit_code == 0, r.output
    assert [int(r["step"]) for r in _rows(out)] == [1, 2, 3]
    resumed = load_checkpoint(out / "lgu_000003.pth")
    assert any(not torch.equal(resumed[k], sd[k]) for k in sd)


def test_trained_checkpoint_runs_the_lgu_matcher(tmp_path):
    ckpt = tmp_path / "ckpt"
    assert _train(ckpt, "--steps", "1").exit_code == 0
    weights = ckpt / "lgu_000001.pth"
    cfg = tmp_path / "every-frame.yaml"  # barely trained: keep every frame
    cfg.write_text("tracking:\n  filter_thresh: -1.0\n  keyframe_thresh: -1.0\n")
    out = tmp_path / "run"
    r = CliRunner().invoke(main, [str(EXAMPLE), "--out", str(out), "--quiet", "--matcher", "lgu",
                                  "--weights", str(weights), "--end", "8", "--image-size", "128x96",
                                  "--no-maps", "--config", str(cfg)], catch_exceptions=False)
    assert r.exit_code == 0, r.output
    traj = read_tum(out / "trajectory.txt")
    assert len(traj) == 8 and np.isfinite(traj.poses).all()
    network = json.loads((out / "report.json").read_text())["network"]  # run under its trainer's rules
    assert network["semantics"] == "lgu-recon" and network["reason"].startswith("lgu_000001.json beside")
    assert network["lgu"] == dataclasses.asdict(LGUOptions())


def test_init_from_droid_trains_only_the_lgu_modules(tmp_path):
    torch.manual_seed(3)
    droid = build_network(NetworkOptions(variant="droid")).state_dict()
    init = tmp_path / "droid.pth"
    torch.save({f"module.{k}": v for k, v in droid.items()}, init)  # the DDP layout of droid.pth
    cfg = load_train_config(CPU_CONFIG, trainable="lgu")
    net = build_model(cfg, init)
    assert float(net.GA.meanMap.bias.detach().abs().max()) == 0.0  # mean on the source pixel, not parked
    out = tmp_path / "ckpt"
    r = _train(out, "--steps", "2", "--init", str(init), "--trainable", "lgu")
    assert r.exit_code == 0, r.output
    trained = load_checkpoint(out / "lgu_000002.pth")
    for k in ("fnet.conv1.weight", "cnet.layer3.1.conv2.weight", "update.delta.2.weight",
              "update.agg.upmask.0.weight"):
        assert torch.equal(trained[k], droid[k][: trained[k].shape[0]]), k
    start = net.state_dict()
    for k in ("GA.covMap.weight", "ofsMap.weight", "update.gru.kanz_glo.spline_weight"):
        assert not torch.equal(trained[k], start[k]), k


def test_bad_training_input(tmp_path):
    r = _train(tmp_path / "a", "--steps", "1", "--init", str(tmp_path / "nope.pth"))
    assert r.exit_code == 2 and "nope.pth" in r.output
    r = CliRunner().invoke(main, ["train", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "no such data folder" in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("stepz: 3\n")
    r = CliRunner().invoke(main, ["train", "--data", "synthetic", "--out", str(tmp_path / "c"),
                                  "--config", str(bad)])
    assert r.exit_code == 2 and "stepz" in r.output and str(bad) in r.output
    r = _train(tmp_path / "d", "--resume")
    assert r.exit_code == 2 and "nothing to resume" in r.output
    assert not (tmp_path / "a").exists() and not (tmp_path / "d").exists()


@pytest.fixture
def deterministic_torch():
    """One intra-op thread and torch's deterministic algorithms for the test, restored after: the
    proof's figures then depend on the seed alone, not on the machine's cores or its load.  One
    thread, because two spin-wait for each other when another process holds a core: on a loaded
    2-core VM the proof took 1378-2288 s on two threads, against 160 s quiet."""
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    yield
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(deterministic)


def test_short_run_improves_held_out_clips(tmp_path, deterministic_torch):
    """Proof of training: 60 CPU steps from a random network (examples/train-cpu.yaml) lower
    the flow loss and the flow end-point error on 8 held-out clips (scenes and camera paths
    never trained on), and raise the share of flow under 1 px.

    Measured on 1 thread with deterministic algorithms, for the test's seed 0 and for seed 1:
    flow loss -10.3 % and -12.5 %, EPE -10.1 % and -11.7 %, share under 1 px 0.139 -> 0.152 and
    0.138 -> 0.153.  The bounds keep 2/3 of seed 0's figures.  (120 steps gave -14.5 % and -17.6 %
    flow loss at twice the time; a peak rate of 8e-4 instead of 4e-4 gave -5.5 % and -25.4 %:
    too uneven across seeds to be a proof.)
    """
    cfg = load_train_config(CPU_CONFIG)
    held = SyntheticSource(tuple(cfg.stream.augment.size), [100, 101, 102, 103])
    rng = np.random.default_rng(7)
    clips = [normalize_scale(sample_clip(held, cfg.stream.n_frames, rng, fmin=cfg.stream.fmin,
                                         fmax=cfg.stream.fmax)) for _ in range(8)]
    torch.manual_seed(cfg.seed)
    before = evaluate(build_model(cfg, None), clips, cfg)
    out = tmp_path / "ckpt"
    r = _train(out, "--steps", "60")
    assert r.exit_code == 0, r.output
    semantics = resolve_semantics(out / "lgu_000060.pth", "lgu")  # the trainer's own rules, from lgu_000060.json
    assert semantics.kind == "lgu-recon" and semantics.lgu == LGUOptions() and "lgu-recon train" in semantics.reason
    after = evaluate(load_network(out / "lgu_000060.pth", NetworkOptions(variant="lgu", lgu=semantics.lgu)),
                     clips, cfg)
    assert after["flow"] < 0.932 * before["flow"], (before, after)
    assert after["epe"] < 0.933 * before["epe"], (before, after)
    assert after["1px"] > 1.061 * before["1px"], (before, after)
