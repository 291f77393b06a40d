"""Loading DROID-SLAM (``droid.pth``) and LGU-SLAM checkpoints.

* ``droid.pth`` (saved from DDP): every key has a ``module.`` prefix; 102 tensors.
* LGU (none published): no prefix, 120 tensors (no ``update.gru.conv*_glo``; adds ``GA.*``,
  ``ofsMap.*``, ``ofs_residual.*`` and ``update.gru.kan*_glo.*``).

Upstream's rule for both: strip ``module.``, keep the first 2 output rows of
``update.{weight,delta}.2.*``, load strictly.  droid.pth can also initialise an LGU network
(:func:`init_lgu_from_droid`): shared modules are copied, the LGU-only modules are set so that the
network computes exactly what DROID computes (see that function).

What an LGU file computes depends on more than its tensors: LGU-SLAM's code skips a lookup sample
whose top-left corner is off the grid and shrinks the level-1 offsets at every lookup, lgu-recon's
defaults do neither (:class:`~lgu_recon.config.model.LGUOptions`), and the same 120 tensors run
under the other rules compute something they were never trained for.  So ``lgu-recon train``
writes the options it trained with beside each checkpoint, ``NAME.json`` next to ``NAME.pth``
(:func:`write_options`), which keeps the ``.pth`` a plain state dict that upstream's loader
reads; :func:`resolve_semantics` takes them from there, and a file without one as upstream's.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Literal

import torch

from ..errors import InputError
from ..io.atomic import write_text_atomic
from .network import DroidNet, LGUNet, build_network
from ..config.model import SEMANTICS, LGUOptions, NetworkOptions

Tensor = torch.Tensor
Layout = Literal["droid", "lgu", "unknown"]

PREFIX = "module."
HEADS = ("update.weight.2.weight", "update.weight.2.bias", "update.delta.2.weight", "update.delta.2.bias")
HEAD_ROWS = 2
GLOBAL_CONVS = ("convz_glo", "convr_glo", "convq_glo")
GLOBAL_KANS = ("kanz_glo", "kanr_glo", "kanq_glo")
LGU_ONLY = ("GA.", "ofsMap.", "ofs_residual.", "update.gru.kan")
FAR_MEAN = 1.0e4
"""Mean residual that puts every Gaussian window outside the grid (mask = identity)."""

WEIGHTS_HELP = ("DROID-SLAM's droid.pth is downloaded by hand from the link in the DROID-SLAM "
                "repository (tools/download_model.sh); no LGU-SLAM weights are published (the 'lgu' "
                "matcher starts from droid.pth); the 'classical' matcher runs without weights")


def load_checkpoint(path: str | Path) -> dict[str, Tensor]:
    """The tensors of a checkpoint file, on the CPU.  Refuses anything but a flat
    ``{name: tensor}`` mapping (pickled code, nested training state, ...) with an :class:`InputError`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such weights file; {WEIGHTS_HELP}")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            obj = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # any parse failure of an untrusted file is the user's input problem
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"{path}: not a plain weights file (torch.load with weights_only refused "
                         f"it: {first[:160]}); export the model's state_dict() and load that") from None
    if not isinstance(obj, dict) or not obj:
        raise InputError(f"{path}: expected a state dict (name -> tensor), found {type(obj).__name__}")
    bad = [k for k, v in obj.items() if not isinstance(k, str) or not isinstance(v, Tensor)]
    if bad:
        raise InputError(f"{path}: holds non-tensor entries ({', '.join(map(str, bad[:3]))}"
                         f"{', ...' if len(bad) > 3 else ''}); expected a plain state dict of tensors "
                         "(e.g. save model.state_dict(), not the training state)")
    return obj


def strip_prefix(sd: dict[str, Tensor]) -> dict[str, Tensor]:
    """Remove every ``module.`` (DDP) prefix from the keys."""
    return {k.replace(PREFIX, ""): v for k, v in sd.items()}


def slice_heads(sd: dict[str, Tensor]) -> dict[str, Tensor]:
    """Keep the first 2 output rows of the flow/weight heads (stored heads may have more)."""
    return {k: (v[:HEAD_ROWS] if k in HEADS else v) for k, v in sd.items()}


def detect_layout(sd: dict[str, Tensor]) -> Layout:
    """``"droid"``, ``"lgu"`` or ``"unknown"`` from the (prefixed or not) key names."""
    keys = set(strip_prefix(sd))
    if "fnet.conv1.weight" not in keys or "update.gru.convz.weight" not in keys:
        return "unknown"
    if "update.gru.convz_glo.weight" in keys and not any(k.startswith(LGU_ONLY) for k in keys):
        return "droid"
    if "update.gru.kanz_glo.spline_weight" in keys and "GA.covMap.weight" in keys:
        return "lgu"
    return "unknown"


def _strict_load(net: torch.nn.Module, sd: dict[str, Tensor], source: str) -> None:
    own = net.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    shapes = sorted(k for k in set(own) & set(sd) if own[k].shape != sd[k].shape)
    if missing or unexpected or shapes:
        parts = [f"{name} {', '.join(keys[:3])}{', ...' if len(keys) > 3 else ''}"
                 for name, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", shapes))
                 if keys]
        raise InputError(f"{source}: does not match the {net.variant} network ({'; '.join(parts)})")
    net.load_state_dict(sd, strict=True)


@torch.no_grad()
def init_lgu_from_droid(net: LGUNet, droid_sd: dict[str, Tensor], source: str = "state dict") -> None:
    """Initialise ``net`` from a DROID state dict so it computes exactly what DROID computes.

    * encoders, update convs, heads and GraphAgg: copied (strict: all of them must be present);
    * KAN gate biases: ``KANLinear.set_affine`` with DROID's ``conv*_glo`` weights -- cubic
      B-splines reproduce an affine map exactly on [-1, 1], where the pooled tanh state lives;
    * ``GA``: ``meanMap`` puts the Gaussian mean ``1e4`` px off the grid, so no window touches the
      volume (the mask is the identity); ``map``/``covMap`` keep their fresh init.  Training from
      here, the mask gets gradient once the self-supervised loss pulls the mean back;
    * ``ofsMap``/``ofs_residual``: zero, so the offsets are 0 and the lookup is DROID's.

    Exact with ``LGUOptions.border == "corner"``; with ``"top_left"`` outputs differ where a window
    touches the grid border.
    """
    sd = slice_heads(strip_prefix(droid_sd))
    glo_keys = [f"update.gru.{name}.{p}" for name in GLOBAL_CONVS for p in ("weight", "bias")]
    glo = {k: sd.pop(k) for k in glo_keys if k in sd}
    own = net.state_dict()
    shared = {k: v for k, v in own.items() if not k.startswith(LGU_ONLY)}
    missing = sorted(set(shared) - set(sd)) + [k for k in glo_keys if k not in glo]
    unexpected = sorted(set(sd) - set(shared))
    if missing or unexpected:
        raise InputError(f"{source}: not a DROID checkpoint (missing {missing[:3]}, unexpected {unexpected[:3]})")
    full = dict(own)
    full.update(sd)
    _strict_load(net, full, source)
    for conv, kan in zip(GLOBAL_CONVS, GLOBAL_KANS):
        layer = getattr(net.update.gru, kan)
        w, b = glo[f"update.gru.{conv}.weight"], glo[f"update.gru.{conv}.bias"]
        layer.set_affine(w[:, :, 0, 0].to(layer.base_weight), b.to(layer.base_weight))
    net.GA.meanMap.weight.zero_()
    net.GA.meanMap.bias.fill_(FAR_MEAN)
    for conv in (net.ofsMap, net.ofs_residual):
        conv.weight.zero_()
        conv.bias.zero_()


def network_from_state_dict(sd: dict[str, Tensor], options: NetworkOptions = NetworkOptions(),
                            source: str = "state dict") -> DroidNet:
    """A network of ``options.variant`` loaded from ``sd`` (either layout; see module docstring)."""
    layout = detect_layout(sd)
    net = build_network(options)
    if layout == "unknown":
        raise InputError(f"{source}: neither a DROID-SLAM nor an LGU-SLAM checkpoint (no "
                         "fnet/update.gru keys of either layout)")
    if layout == "lgu" and options.variant == "droid":
        raise InputError(f"{source}: holds LGU-SLAM weights; use them with the 'lgu' matcher")
    if layout == "droid" and options.variant == "lgu":
        init_lgu_from_droid(net, sd, source)
    else:
        _strict_load(net, slice_heads(strip_prefix(sd)), source)
    return net.eval()


def load_network(path: str | Path, options: NetworkOptions = NetworkOptions()) -> DroidNet:
    """:func:`network_from_state_dict` of :func:`load_checkpoint` ``(path)``."""
    return network_from_state_dict(load_checkpoint(path), options, source=str(path))


OPTIONS_FORMAT = "lgu-recon network options"
"""The ``format`` entry of a ``NAME.json`` beside a checkpoint."""


def options_file(weights: str | Path) -> Path:
    """Where the options of checkpoint ``weights`` are written: ``NAME.json`` beside ``NAME.pth``."""
    return Path(weights).with_suffix(".json")


def write_options(weights: str | Path, options: NetworkOptions, **provenance) -> Path:
    """Write ``options`` (and ``provenance``, e.g. ``trained_by``, ``step``) to the options file
    of ``weights``; returns its path."""
    record = {"format": OPTIONS_FORMAT, "variant": options.variant, "lgu": asdict(options.lgu),
              "grid": "network (intrinsics / 8, feature u centred at image pixel 8u)", **provenance}
    path = options_file(weights)
    write_text_atomic(path, json.dumps(record, indent=1) + "\n")
    return path


def read_options(weights: str | Path) -> tuple[LGUOptions, dict] | None:
    """The LGU options and the whole record of the options file of ``weights``; ``None`` where
    there is none.  A file that is not one :func:`write_options` wrote is an :class:`InputError`."""
    path = options_file(weights)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
        if record.get("format") != OPTIONS_FORMAT:
            raise ValueError(f"format is {record.get('format')!r}, not {OPTIONS_FORMAT!r}")
        known = {f.name for f in fields(LGUOptions)}
        unknown = sorted(set(record["lgu"]) - known)
        if unknown:
            raise ValueError(f"unknown LGU options {', '.join(unknown)}")
        return LGUOptions(**record["lgu"]), record
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise InputError(f"{path}: not the options of {Path(weights).name} ({e}); remove it to run "
                         "the weights as LGU-SLAM's, or pass --lgu-semantics") from None


@dataclass(frozen=True)
class Semantics:
    """How an LGU network runs a checkpoint: its options and why."""

    lgu: LGUOptions
    kind: str  # "lgu-recon" or "upstream"
    reason: str

    def report(self) -> dict:
        return {"semantics": self.kind, "reason": self.reason, "lgu": asdict(self.lgu)}


def resolve_semantics(weights: str | Path, layout: Layout, choice: str = "auto") -> Semantics:
    """The rules an LGU network runs the checkpoint ``weights`` (of ``layout``) under.

    ``choice`` (one of :data:`~lgu_recon.config.model.SEMANTICS`): ``auto`` takes the options file
    where there is one; an LGU-layout file without one is LGU-SLAM's and runs as its code does
    (:meth:`LGUOptions.upstream`); droid.pth initialises the LGU modules to compute DROID's
    result, exactly so under lgu-recon's defaults.  ``upstream`` and ``lgu-recon`` override: the
    former LGU-SLAM's code, the latter the options file's options or lgu-recon's defaults.
    """
    if choice not in SEMANTICS:
        raise InputError(f"unknown LGU semantics {choice!r}; use one of {', '.join(SEMANTICS)}")
    if choice == "upstream":
        return Semantics(LGUOptions.upstream(), "upstream", "asked for (--lgu-semantics upstream)")
    own = read_options(weights)
    name = options_file(weights).name
    if own is not None:
        by = own[1].get("trained_by", "an unnamed writer")
        return Semantics(own[0], "lgu-recon", f"{name} beside the weights (written by {by})")
    if choice == "lgu-recon":
        return Semantics(LGUOptions(), "lgu-recon", "asked for (--lgu-semantics lgu-recon); lgu-recon's defaults")
    if layout == "lgu":
        return Semantics(LGUOptions.upstream(), "upstream",
                         f"no {name} beside the weights: taken as trained by LGU-SLAM's code")
    return Semantics(LGUOptions(), "lgu-recon",
                     "DROID weights: the LGU modules are set to compute DROID's result, exact under "
                     "lgu-recon's defaults")


def describe_checkpoint(path: str | Path) -> str:
    """A few lines about a weights file, for ``lgu-recon weights FILE``."""
    path = Path(path)
    sd = load_checkpoint(path)
    layout = detect_layout(sd)
    prefixed = sum(k.startswith(PREFIX) for k in sd)
    n_params = sum(v.numel() for v in sd.values())
    dtypes = sorted({str(v.dtype).replace("torch.", "") for v in sd.values()})
    lines = [f"file:       {path} ({path.stat().st_size / 2 ** 20:.1f} MiB)",
             f"layout:     {layout}",
             f"tensors:    {len(sd)} ({n_params / 1e6:.2f}M values, {', '.join(dtypes)})",
             f"prefix:     {'module. on ' + str(prefixed) + ' keys (DDP)' if prefixed else 'none'}"]
    stripped = strip_prefix(sd)
    rows = [stripped[k].shape[0] for k in HEADS if k in stripped]
    if rows:
        lines.append(f"heads:      {max(rows)} output rows stored, {HEAD_ROWS} used")
    usable = {"droid": "matchers 'droid' and 'lgu' (LGU modules initialised to reproduce DROID)",
              "lgu": "matcher 'lgu'", "unknown": "none"}[layout]
    if layout != "unknown":
        try:
            network_from_state_dict(sd, NetworkOptions(variant=layout), source=str(path))
        except InputError as e:
            usable = f"none: {e}"
    lines.append(f"usable by:  {usable}")
    if layout != "unknown":
        try:
            sem = resolve_semantics(path, layout)
            lines.append(f"semantics:  {sem.kind} for the 'lgu' matcher ({sem.reason})")
        except InputError as e:
            lines.append(f"semantics:  none: {e}")
    return "\n".join(lines)
