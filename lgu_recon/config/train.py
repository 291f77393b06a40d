"""The options of ``lgu-recon train`` (``--config FILE`` overrides any of them): the training run,
its clips, frame graphs and loss weights."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from ..errors import InputError
from .options import BAOptions

Trainable = Literal["lgu", "all"]
SelfLossForm = Literal["paper", "upstream"]


@dataclass(frozen=True)
class AugmentOptions:
    """DROID's RGB-D augmentation."""

    size: tuple[int, int] = (384, 512)
    """Output ``(H, W)``, multiples of 8 (the crop)."""
    jitter: float = 0.25
    """Brightness, contrast and saturation factors are drawn from ``[1 - jitter, 1 + jitter]``."""
    hue: float = 0.4 / math.pi
    """Hue shift drawn from ``[-hue, hue]`` of a full turn."""
    grayscale_prob: float = 0.1
    log2_scale: tuple[float, float] = (0.0, 0.25)
    """Up-scaling ``2 ** U(lo, hi)`` on top of the scale that makes the crop fit."""

    def __post_init__(self):
        if len(self.size) != 2 or any(int(s) % 8 or int(s) < 64 for s in self.size):
            raise ValueError(f"augment size must be (H, W), multiples of 8 and >= 64; got {self.size}")


@dataclass(frozen=True)
class StreamOptions:
    """How :class:`ClipStream` draws clips."""

    n_frames: int = 4
    fmin: float = 8.0
    fmax: float = 96.0
    max_stride: int = 8
    augment: AugmentOptions = field(default_factory=AugmentOptions)


@dataclass(frozen=True)
class LossWeights:
    """Weights of eq. 10 (the paper's lambda_1..4) and the iteration discount."""

    pose: float = 10.0
    flow: float = 0.05
    residual: float = 0.01
    self_supervised: float = 0.08
    gamma: float = 0.9
    self_form: SelfLossForm = "paper"
    """``paper``: eq. 9, ``|mu - P|^2 / (2 det) + log(det) / 2`` with the post-BA reprojection
    ``P`` as a (detached) target.  ``upstream``: LGU's code, ``| |P| - |mu| | / (2 theta) +
    log(sqrt(theta))`` with ``theta = 2 det``, norms of the position vectors, gradients into
    ``P``, last 5 iterations only."""

    def __post_init__(self):
        if self.self_form not in ("paper", "upstream"):
            raise ValueError(f"unknown self-supervised loss form {self.self_form!r}; use 'paper' or 'upstream'")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError("gamma must be in (0, 1]")


@dataclass(frozen=True)
class GraphOptions:
    """Frame graph of a clip (DROID's ``build_frame_graph``)."""

    radius: int = 2
    """Frames at most this far apart are always connected (both directions)."""
    max_edges: int = 24
    """Further edges, nearest in ground-truth flow first, are added up to this many in total..."""
    flow_thresh: float = 24.0
    """...while their mean flow (grid pixels, averaged both ways) is below this."""
    flow_prob: float = 0.5
    """Probability of a flow-built graph per clip; otherwise only the ``radius`` edges."""

    def __post_init__(self):
        if self.radius < 1 or self.max_edges < 1 or not 0.0 <= self.flow_prob <= 1.0:
            raise ValueError("graph radius and max_edges must be >= 1 and flow_prob in [0, 1]")


@dataclass(frozen=True)
class TrainConfig:
    """Every training setting; ``lgu-recon train --config FILE`` overrides any of them."""

    variant: Literal["lgu", "droid"] = "lgu"
    trainable: Trainable = "lgu"
    """``lgu``: only GA, ofsMap, ofs_residual and the KAN gate biases learn (the rest stays at
    the --init weights); ``all``: every parameter."""
    steps: int = 250_000
    batch: int = 2
    """Clips per optimiser step (gradients are accumulated clip by clip)."""
    lr: float = 1.3e-4
    weight_decay: float = 1e-5
    pct_start: float = 0.01
    clip_grad: float = 2.5
    amp: bool = True
    """fp16 autocast for the network on CUDA (BA and losses stay float32); ignored on the CPU."""
    iters: int = 8
    fixed: int = 2
    restart_prob: float = 0.2
    """After each forward, continue from the detached estimate with this probability."""
    checkpoint_every: int = 1000
    workers: int = 2
    seed: int = 0
    device: str = "auto"
    data_kind: Literal["auto", "synthetic", "tartanair", "tum"] = "auto"
    synthetic_seeds: int = 8
    """Number of synthetic scenes to train on (seeds 0..n-1; held-out clips use others)."""
    losses: LossWeights = field(default_factory=LossWeights)
    graph: GraphOptions = field(default_factory=GraphOptions)
    stream: StreamOptions = field(default_factory=StreamOptions)
    ba: BAOptions = field(default_factory=BAOptions)

    def __post_init__(self):
        if self.variant not in ("lgu", "droid") or self.trainable not in ("lgu", "all"):
            raise InputError("train: variant must be lgu or droid, trainable lgu or all")
        if self.variant == "droid" and self.trainable == "lgu":
            raise InputError("train: a DROID network has no LGU modules; use trainable: all")
        if min(self.steps, self.batch, self.iters, self.checkpoint_every) < 1:
            raise InputError("train: steps, batch, iters and checkpoint_every must be >= 1")
        if self.fixed < 1 or self.fixed >= self.stream.n_frames:
            raise InputError("train: fixed must be >= 1 and below the clip length (stream.n_frames)")
