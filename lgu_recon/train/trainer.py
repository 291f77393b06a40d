"""The trainer behind ``lgu-recon train``: fine-tunes LGU-SLAM (or DROID-SLAM) on posed RGB-D clips.

Upstream's LGU recipe by default (TartanAir, batch 2, clips of 4 frames, 8 iterations, Adam
1.3e-4 with weight decay 1e-5, one-cycle schedule, gradient norm clipped at 2.5, loss weights
10 / 0.05 / 0.01 / 0.08), starting from ``droid.pth`` with only the LGU modules trainable.

The output folder holds ``lgu_<step>.pth`` checkpoints (plain state dicts in the checkpoint
layout of the network, loadable with ``--matcher lgu --weights FILE``), each with the network
options it was trained under beside it in ``lgu_<step>.json``
(:func:`~lgu_recon.model.checkpoints.write_options`), ``state.pt`` (model,
optimiser, schedule and step, for ``--resume``), ``log.csv`` (one row per step) and
``loss.png``.  Every file is written to a temporary name first and renamed.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..config import merge, read_yaml
from ..config.train import TrainConfig, Trainable
from ..errors import InputError
from ..geometry.grid import NETWORK
from ..io.atomic import replacing
from ..model.checkpoints import LGU_ONLY, load_checkpoint, network_from_state_dict, write_options
from ..model.network import DroidNet, build_network
from ..config.model import NetworkOptions
from .data import Clip, ClipStream, open_source
from .losses import Truth, training_loss
from .unroll import frame_graph, initial_estimate, unroll

LOG_COLUMNS = ["step", "loss", "pose", "flow", "residual", "self", "epe", "1px", "rot_deg",
               "trans", "lr", "seconds"]


def load_train_config(path: Path | None = None, **overrides) -> TrainConfig:
    """Defaults, then the YAML file ``path``, then ``overrides`` (None values are skipped)."""
    cfg = TrainConfig()
    if path is not None:
        data = read_yaml(Path(path))
        try:
            cfg = merge(cfg, data, str(path))
        except (TypeError, ValueError) as e:
            raise InputError(f"{path}: {e}") from None
    updates = {k: v for k, v in overrides.items() if v is not None}
    return dataclasses.replace(cfg, **updates)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise InputError(f"unknown device {name!r}; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {name}: CUDA is not available on this machine; use --device cpu")
    return dev


def build_model(cfg: TrainConfig, init: Path | None) -> DroidNet:
    """The network to train: from ``init`` (droid.pth or an LGU checkpoint) or fresh.

    From droid.pth the LGU modules take the values that make the network compute DROID's
    output, except the Gaussian mean decoder: inference parks the mean far off the grid (an
    identity mask), which the self-supervised loss could never pull back, so training starts it
    at LGU's own initialisation (zero residual: the mean on the source pixel).
    """
    options = NetworkOptions(variant=cfg.variant)
    if init is None:
        return build_network(options)
    sd = load_checkpoint(init)
    net = network_from_state_dict(sd, options, source=str(init))
    if cfg.variant == "lgu" and not any(k.replace("module.", "").startswith(LGU_ONLY) for k in sd):
        with torch.no_grad():
            net.GA.meanMap.weight.zero_()
            net.GA.meanMap.bias.zero_()
    return net


def set_trainable(net: DroidNet, trainable: Trainable) -> list[torch.nn.Parameter]:
    """Mark the parameters that learn; returns them."""
    params = []
    for name, p in net.named_parameters():
        p.requires_grad_(trainable == "all" or name.startswith(LGU_ONLY))
        if p.requires_grad:
            params.append(p)
    return params


def clip_forward(net: DroidNet, clip: Clip, cfg: TrainConfig, rng: np.random.Generator,
                 autocast: torch.dtype | None, use_flow_graph: bool | None = None):
    """One clip: graph, unroll, loss -> yields ``(loss, metrics)`` per restart."""
    truth = Truth(clip.poses, clip.disps, clip.intrinsics)
    if use_flow_graph is None:
        use_flow_graph = bool(rng.random() < cfg.graph.flow_prob)
    ii, jj = frame_graph(clip.poses, NETWORK.pick(clip.disps), NETWORK.intrinsics(clip.intrinsics),
                         cfg.graph, use_flow_graph)
    h, w = NETWORK.size(tuple(clip.images.shape[-2:]))
    poses, disps = initial_estimate(clip.poses, (h, w), cfg.fixed)
    while True:
        result = unroll(net, clip.images, clip.intrinsics, poses, disps, ii, jj, iters=cfg.iters,
                        fixed=cfg.fixed, ba=cfg.ba, autocast=autocast)
        loss, metrics = training_loss(result, truth, cfg.losses)
        yield loss, metrics
        if rng.random() >= cfg.restart_prob:
            return
        poses, disps = result.iterations[-1].poses.detach(), result.iterations[-1].disps.detach()


@torch.no_grad()
def evaluate(net: DroidNet, clips: list[Clip], cfg: TrainConfig) -> dict[str, float]:
    """Mean metrics of :func:`training_loss` on fixed clips (radius graph, no restarts, eval mode)."""
    was_training = net.training
    net.eval()
    rows = []
    dev = next(net.parameters()).device
    for clip in clips:
        clip = clip.to(dev)
        truth = Truth(clip.poses, clip.disps, clip.intrinsics)
        ii, jj = frame_graph(clip.poses, NETWORK.pick(clip.disps), NETWORK.intrinsics(clip.intrinsics),
                             cfg.graph, use_flow=False)
        h, w = NETWORK.size(tuple(clip.images.shape[-2:]))
        poses, disps = initial_estimate(clip.poses, (h, w), cfg.fixed)
        result = unroll(net, clip.images, clip.intrinsics, poses, disps, ii, jj, iters=cfg.iters,
                        fixed=cfg.fixed, ba=cfg.ba)
        rows.append(training_loss(result, truth, cfg.losses)[1])
    net.train(was_training)
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def _save_atomic(obj, path: Path) -> None:
    with replacing(path) as tmp:
        torch.save(obj, tmp)


def _plot_log(log_path: Path, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = np.array([int(r["step"]) for r in rows])
    window = max(len(rows) // 50, 1)

    def smooth(x):  # running mean over `window` steps (clips vary a lot from step to step)
        c = np.cumsum(np.insert(np.asarray(x, dtype=float), 0, 0.0))
        return (c[window:] - c[:-window]) / window

    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for i, key in enumerate(("loss", "pose", "flow", "residual", "self")):
        y = [float(r[key]) for r in rows]
        ax[0].plot(steps, y, color=f"C{i}", lw=0.5, alpha=0.25)
        ax[0].plot(steps[window - 1:], smooth(y), color=f"C{i}", lw=1.5, label=key)
    ax[0].set_yscale("symlog", linthresh=1e-2)  # the self-supervised term can be negative
    ax[0].set_xlabel("step")
    ax[0].legend(fontsize=7)
    ax[0].set_title(f"training loss terms (running mean of {window})")
    epe = [float(r["epe"]) for r in rows]
    ax[1].plot(steps, epe, color="C0", lw=0.5, alpha=0.25)
    ax[1].plot(steps[window - 1:], smooth(epe), color="C0", lw=1.5)
    ax[1].set_xlabel("step")
    ax[1].set_title("flow end-point error, px (last iteration)")
    fig.tight_layout()
    with replacing(out, ".tmp.png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def train(cfg: TrainConfig, data: str | Path, out: Path, init: Path | None = None,
          resume: bool = False, progress: bool = True) -> Path:
    """Train and return the last checkpoint; see the module docstring for the outputs."""
    out = Path(out)
    state_path, log_path = out / "state.pt", out / "log.csv"
    if out.exists() and any(out.iterdir()) and not resume:
        raise InputError(f"{out}: output folder is not empty; pass --resume to continue the run "
                         "in it, or choose a new folder")
    if resume and not state_path.is_file():
        raise InputError(f"{state_path}: nothing to resume (no state.pt); start without --resume")
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    size = tuple(cfg.stream.augment.size)
    source = open_source(data, cfg.data_kind, size, list(range(cfg.synthetic_seeds)))
    net = build_model(cfg, None if resume else init).to(device)
    params = set_trainable(net, cfg.trainable)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=cfg.steps + 100,
                                                pct_start=cfg.pct_start, cycle_momentum=False,
                                                anneal_strategy="linear")
    amp = cfg.amp and device.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    step = 0
    if resume:
        state = torch.load(state_path, map_location=device, weights_only=True)
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        sched.total_steps = max(sched.total_steps, cfg.steps + 100)  # resumed with more --steps
        scaler.load_state_dict(state["scaler"])
        step = int(state["step"])
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(cfg.seed + step)
    stream = ClipStream(source, cfg.stream, seed=cfg.seed + 1000 * step)
    loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=cfg.workers,
                                         persistent_workers=cfg.workers > 0)
    clips = iter(loader)
    new_log = not log_path.is_file()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=step, unit="step", desc="training", dynamic_ncols=True)
    net.train()
    last = out / f"{cfg.variant}_{step:06d}.pth"
    t0 = time.monotonic()
    with open(log_path, "a", newline="") as logf:
        log = csv.DictWriter(logf, fieldnames=LOG_COLUMNS)
        if new_log:
            log.writeheader()
        while step < cfg.steps:
            opt.zero_grad(set_to_none=True)
            rows = []
            for _ in range(cfg.batch):
                clip = next(clips).to(device)
                for loss, metrics in clip_forward(net, clip, cfg, rng, torch.float16 if amp else None):
                    if not math.isfinite(float(loss.detach())):
                        raise RuntimeError(f"step {step}: the loss is not finite ({metrics})")
                    scaler.scale(loss / cfg.batch).backward()
                    rows.append(metrics)
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(params, cfg.clip_grad)
            scaler.step(opt)
            scaler.update()
            sched.step()
            step += 1
            row = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
            row.update(step=step, lr=sched.get_last_lr()[0], seconds=time.monotonic() - t0)
            log.writerow({k: row[k] for k in LOG_COLUMNS})
            logf.flush()
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{row['loss']:.3f}", epe=f"{row['epe']:.2f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                last = out / f"{cfg.variant}_{step:06d}.pth"
                _save_atomic(net.state_dict(), last)
                write_options(last, net.options, trained_by=f"lgu-recon train {__version__}", step=step)
                _save_atomic({"model": net.state_dict(), "optimizer": opt.state_dict(),
                              "scheduler": sched.state_dict(), "scaler": scaler.state_dict(),
                              "step": step}, state_path)
    if bar is not None:
        bar.close()
    _plot_log(log_path, out / "loss.png")
    return last
