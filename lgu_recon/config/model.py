"""Every choice where LGU-SLAM's code, its paper and its history disagree, as typed options.

Defaults follow one rule: a **hyperparameter** takes the value of LGU's code at HEAD (a4166b2),
since that is what any LGU checkpoint was trained with; a **bug or quirk** takes the correct /
paper semantics, with a flag that reproduces the upstream code.  :meth:`LGUOptions.upstream`
returns the setting that reproduces LGU's code as shipped; a checkpoint says which of the two it
was trained under (:func:`lgu_recon.model.checkpoints.resolve_semantics`).

Where LGU-SLAM's code (HEAD a4166b2) has a defect that no checkpoint can have learned to rely on,
lgu-recon does what the code means, with no flag:

- Its on-the-fly deformable sampler (``lowMem_defSample``, the backend's path) indexes the offsets
  by ``b * n`` with ``n`` always 0, so every edge samples with edge 0's offsets.  lgu-recon gives
  each edge its own: training only ever ran the volume path, where each edge has its own, so the
  weights expect that.  The backend path applies no Gaussian mask, upstream and here.
- ``gru_kanBias.py`` ends in git merge-conflict markers whose other side is empty (a
  SyntaxError: the module cannot be imported as shipped).  lgu-recon's KAN-bias GRU is the class
  above them (``convz``/``convr``/``convq`` plus ``kan*_glo`` on the pooled state), whose
  120-tensor layout LGU's train.py saves.  Another version of that file in LGU's history
  (599c62a, a cross-attention GRU) has no ``convz``; its checkpoints are refused as unknown.
- Its motion filter and factor graph pass the ``(corr, mean, theta)`` tuple that ``CorrBlock``
  returns to the update operator, which fails (``'tuple' object has no attribute 'view'``,
  CUEMP issue #5).  lgu-recon hands the update operator the correlation features (the tuple's
  first element), the input its first layer is built for.
- Its grid is fixed at 48x64 (384x512 images only); lgu-recon builds it from the input.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

Border = Literal["corner", "top_left"]
"""Which bilinear corners of a correlation sample count as inside the grid (:mod:`lgu_recon.ops.correlation`)."""
Variant = Literal["droid", "lgu"]
Activation = Literal["tanh", "gelu"]
ThetaSource = Literal["filtered", "original"]
SEMANTICS = ("auto", "upstream", "lgu-recon")
"""Which rules an LGU checkpoint runs under (``--lgu-semantics``; see
:func:`lgu_recon.model.checkpoints.resolve_semantics`)."""


@dataclass(frozen=True)
class LGUOptions:
    """LGU-specific settings (ignored by the DROID variant)."""

    gaussian_radius: int = 4
    """Half-size of the Gaussian mask window (paper sec. III-B "r_1").  4 at HEAD; 6 before commit
    982662e (2024-11-27).  Which one trained the paper's weights is unknown."""
    gaussian_strength: float = 3.0
    """``s``: mask gain, ``C' = C + s * N(X) * C`` (paper and code agree).  0 disables the mask."""
    cov_alpha: float = 5.0
    """``alpha``: variances are ``alpha * sigmoid(norm(covMap)) + beta`` (paper eq. 4, code)."""
    cov_beta: float = 0.05
    """``beta`` of the same formula (paper eq. 4, code)."""
    two_pi: float = 6.28
    """The Gaussian's normaliser.  The code writes 6.28, the paper 2*pi (0.05 % apart); code kept."""
    encoder_activation: Activation = "tanh"
    """Activation after ``GA.map``: tanh in the code, GeLU in the paper (eq. 3); code kept."""
    offset_scale: float = 4.0
    """``tau_s``: offsets are ``tanh(norm(.)) * tau_s`` (paper eq. 6, code)."""
    theta_radius: int = 1
    """Radius of the level-1 window whose variance gives the soft offset mask (paper eq. 7).  1 at
    HEAD; 2 before commit ae1b236 (2024-11-27)."""
    theta_source: ThetaSource = "filtered"
    """Which level-1 volume the soft mask reads: the Gaussian-filtered one (code) or the original
    (paper figure, ``Theta(C_ori)``).  The code's choice is kept: it is what trained weights saw."""
    decay_level1_offsets: bool = False
    """Upstream quirk: the volume path stores the masked level-1 offsets back, so they shrink
    geometrically with every lookup.  Off by default (paper eq. 7 masks the predicted offsets
    once per lookup); ``True`` reproduces the code."""
    border: Border = "corner"
    """Border rule of the volume lookups.  LGU's volume kernels skip a sample whose top-left
    corner is outside (``"top_left"``); DROID's kernels and LGU's own on-the-fly sampler check each
    corner (``"corner"``, plain zero padding).  ``"corner"`` is the default: it is correct bilinear
    sampling, agrees with the on-the-fly path, and keeps a droid.pth-initialised LGU net exactly
    equal to DROID.  The on-the-fly path always uses ``"corner"``, as upstream."""

    def __post_init__(self):
        if self.gaussian_radius < 0 or self.theta_radius < 1:
            raise ValueError("gaussian_radius must be >= 0 and theta_radius >= 1")
        if self.cov_beta <= 0 or self.cov_alpha < 0:
            raise ValueError("cov_beta must be > 0 and cov_alpha >= 0 (variances must stay positive)")
        if self.encoder_activation not in ("tanh", "gelu"):
            raise ValueError(f"unknown encoder_activation {self.encoder_activation!r}")
        if self.theta_source not in ("filtered", "original"):
            raise ValueError(f"unknown theta_source {self.theta_source!r}")
        if self.border not in ("corner", "top_left"):
            raise ValueError(f"unknown border rule {self.border!r}")

    @classmethod
    def upstream(cls, *, before_2024_11_27: bool = False) -> LGUOptions:
        """LGU's code as shipped at HEAD (or, with the flag, the first release's radii)."""
        opts = cls(decay_level1_offsets=True, border="top_left")
        return replace(opts, gaussian_radius=6, theta_radius=2) if before_2024_11_27 else opts


@dataclass(frozen=True)
class NetworkOptions:
    """Which network to build, and LGU's settings."""

    variant: Variant = "droid"
    lgu: LGUOptions = field(default_factory=LGUOptions)

    def __post_init__(self):
        if self.variant not in ("droid", "lgu"):
            raise ValueError(f"unknown network variant {self.variant!r}; use 'droid' or 'lgu'")
