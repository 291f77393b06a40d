"""The learned matcher: DROID-SLAM's or LGU-SLAM's update operator behind the matcher contract.

Per frame, :meth:`NetworkMatcher.features` runs ``fnet`` (correlation features); ``cnet`` (hidden
state and context) runs lazily, the first time a frame is the source of an edge or the reference
of the motion filter, and is memoised in the frame's feature dict.

Per edge, keyed by the input frame ids ``(id_i, id_j)`` (stable under keyframe removal), the
matcher keeps DROID's edge state: the GRU hidden state (initialised from frame ``i``'s context),
the correlation (volume pyramid, or target features for on-the-fly lookup; LGU: offsets), and the
last target.  Each :meth:`match` is one update step: motion features ``[coords - grid,
target - coords]``, correlation lookup at ``coords``, GRU, and heads; targets are
``coords + delta``.  Edges absent from a call are dropped: the graph passes all its active edges
on every update, and an edge that leaves is never updated again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from ..config.options import NetworkMatcherOptions
from ..errors import InputError
from ..geometry.grid import NETWORK
from ..geometry.projective import coords_grid
from ..model.checkpoints import (WEIGHTS_HELP, detect_layout, load_checkpoint, network_from_state_dict,
                                 resolve_semantics)
from ..model.network import FEATURE_DIM, MIN_GRID, CorrState, DroidNet
from ..model.update import HIDDEN
from ..config.model import LGUOptions, NetworkOptions
from ..ops.correlation import LEVELS, RADIUS
from .base import Correspondences, Matcher

Tensor = torch.Tensor
@dataclass
class _Edge:
    corr: CorrState  # of this edge alone (batch of 1)
    net: Tensor  # (1, 128, h, w) GRU hidden state
    target: Tensor  # (1, h, w, 2) last target (initially the reprojection)


class NetworkMatcher(Matcher):
    """The DROID or LGU network as a :class:`Matcher`; see the module docstring."""

    grid = NETWORK  # the weights were trained with intrinsics / 8

    def __init__(self, network: DroidNet, options: NetworkMatcherOptions = NetworkMatcherOptions(), *,
                 device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                 checkpoint: dict | None = None):
        """``checkpoint``: the weights file, its layout and the rules an LGU file runs under
        (:meth:`weights`), as :func:`load_network_matcher` found them."""
        self.network = network.to(device=device, dtype=dtype).eval()
        self.options = options
        self.device, self.dtype = torch.device(device), dtype
        self.name = network.variant
        self._edges: dict[tuple[int, int], _Edge] = {}
        self._upmasks: dict[int, Tensor] = {}
        if options.volume_dtype == "auto":
            self.volume_dtype = torch.float16 if self.device.type == "cuda" else dtype
        else:
            self.volume_dtype = getattr(torch, options.volume_dtype)
        self._peak = {"edges": 0, "state_bytes": 0, "update_edges": 0}
        self._grid_size: tuple[int, int] | None = None
        self.checkpoint = checkpoint or {}

    # -- per frame ---------------------------------------------------------------------------
    @torch.no_grad()
    def features(self, image: Tensor) -> dict[str, Tensor]:
        H, W = image.shape[-2:]
        s = self.grid.stride
        if H % s or W % s or H < s * MIN_GRID or W < s * MIN_GRID:
            raise InputError(f"the {self.name} network needs a working size that is a multiple of "
                             f"{s} and at least {s * MIN_GRID} px per side; got {W}x{H} "
                             "(choose another --image-size)")
        image = image.to(self.device)
        return {"image": image, "fmap": self.network.encode_features(image[None])[0]}

    @torch.no_grad()
    def _context(self, feats: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Hidden state and context ``(128, h, w)`` of a frame (computed once, memoised)."""
        if "net" not in feats:
            net, inp = self.network.encode_context(feats["image"][None])
            feats["net"], feats["inp"] = net[0], inp[0]
        return feats["net"], feats["inp"]

    @torch.no_grad()
    def motion(self, ref: dict[str, Tensor], new: dict[str, Tensor], state=None) -> tuple[float, None]:
        """Mean ``|delta|`` of one update at zero flow from ``ref`` to ``new`` (DROID's filter;
        no state)."""
        net, inp = self._context(ref)
        state = self.network.correlation(ref["fmap"][None], new["fmap"][None])
        h, w = net.shape[-2:]
        coords = coords_grid(h, w, dtype=self.dtype, device=self.device)[None]
        corr, _ = self.network.lookup(state, coords)
        out = self.network.update(net[None], inp[None], corr)
        return float(out.delta.norm(dim=-1).mean()), None

    # -- per edge ----------------------------------------------------------------------------
    def _volume_bytes(self) -> int:
        return sum(e.corr.nbytes() for e in self._edges.values() if not e.corr.on_the_fly)

    def _volume_itemsize(self) -> int:
        return torch.empty((), dtype=self.volume_dtype).element_size()

    def _edge_bytes(self, e: _Edge) -> int:
        return e.corr.nbytes() + e.net.numel() * e.net.element_size() + e.target.numel() * e.target.element_size()

    def weights(self) -> dict:
        return self.checkpoint

    def stats(self) -> dict:
        """Memory figures of the run so far: the estimated state of one edge at this grid (volume
        and on-the-fly), the most edges and state bytes held at once, the largest update batch,
        and on CUDA the allocator's peak."""
        out = {"volume_dtype": str(self.volume_dtype).replace("torch.", ""),
               "update_chunk": self.options.update_chunk,
               "peak_edges": self._peak["edges"],
               "peak_edge_state_mb": round(self._peak["state_bytes"] / 2 ** 20, 1),
               "peak_update_edges": self._peak["update_edges"]}
        if self._grid_size is not None:
            h, w = self._grid_size
            for mode in ("volume", "on_the_fly"):
                n = edge_state_bytes(self.network, h, w, on_the_fly=mode == "on_the_fly",
                                     itemsize=torch.empty((), dtype=self.dtype).element_size(),
                                     volume_itemsize=self._volume_itemsize())
                out[f"edge_mb_{mode}"] = round(n / 2 ** 20, 3)
        if self.device.type == "cuda":
            out["cuda_peak_allocated_mb"] = round(torch.cuda.max_memory_allocated(self.device) / 2 ** 20, 1)
        return out

    def _build_edges(self, buffer, new: list[tuple[tuple[int, int], int, int, Tensor]]) -> None:
        """Create the state of new edges ``(key, slot_i, slot_j, coords (h, w, 2))``."""
        o = self.options
        used = self._volume_bytes()
        budget = o.volume_budget_mb * 2 ** 20
        for s in range(0, len(new), o.chunk):
            part = new[s:s + o.chunk]
            f1 = torch.stack([buffer.features_of(i)["fmap"] for _, i, _, _ in part])
            f2 = torch.stack([buffer.features_of(j)["fmap"] for _, _, j, _ in part])
            h, w = f1.shape[-2:]
            per_edge = volume_bytes(h, w, self._volume_itemsize())
            on_the_fly = o.corr_impl == "on_the_fly" or (
                o.corr_impl == "auto" and used + per_edge * len(part) > budget)
            state = self.network.correlation(f1, f2, on_the_fly=on_the_fly,
                                             volume_dtype=self.volume_dtype)
            used += 0 if on_the_fly else per_edge * len(part)
            for k, (key, i, _, c) in enumerate(part):
                net, _ = self._context(buffer.features_of(i))
                self._edges[key] = _Edge(state.select(slice(k, k + 1)), net[None].clone(), c[None].clone())

    @torch.no_grad()
    def match(self, buffer, ii: Tensor, jj: Tensor, coords: Tensor) -> Correspondences:
        ids = buffer.frame_ids[: buffer.n].tolist()
        slots_i, slots_j = ii.tolist(), jj.tolist()
        keys = [(ids[i], ids[j]) for i, j in zip(slots_i, slots_j)]
        wanted = set(keys)
        self._edges = {k: e for k, e in self._edges.items() if k in wanted}
        if not keys:
            return Correspondences(coords.clone(), torch.zeros_like(coords), coords.new_zeros(coords.shape[:3]))
        coords_n = coords.to(device=self.device, dtype=self.dtype)
        new = [(k, i, j, coords_n[e]) for e, (k, i, j) in enumerate(zip(keys, slots_i, slots_j))
               if k not in self._edges]
        self._build_edges(buffer, list({n[0]: n for n in new}.values()))

        edges = [self._edges[k] for k in keys]
        looked = [self.network.lookup(e.corr, coords_n[k:k + 1]) for k, e in enumerate(edges)]
        corr = torch.cat([c for c, _ in looked])
        net = torch.cat([e.net for e in edges])
        inp = torch.stack([self._context(buffer.features_of(i))[1] for i in slots_i])
        h, w = coords.shape[1:3]
        grid = coords_grid(h, w, dtype=self.dtype, device=self.device)
        target = torch.cat([e.target for e in edges])
        motion = torch.cat([coords_n - grid, target - coords_n], dim=-1).permute(0, 3, 1, 2)
        ii_dev = ii.to(self.device)
        out = self.network.update(net, inp, corr, motion, ii_dev, chunk=self.options.update_chunk)
        self._grid_size = (h, w)
        p = self._peak
        p["edges"] = max(p["edges"], len(self._edges))
        p["state_bytes"] = max(p["state_bytes"], sum(self._edge_bytes(e) for e in self._edges.values()))
        p["update_edges"] = max(p["update_edges"], min(len(keys), self.options.update_chunk))

        targets = coords_n + out.delta
        for k, (e, (_, state)) in enumerate(zip(edges, looked)):
            e.corr, e.net, e.target = state, out.net[k:k + 1], targets[k:k + 1]
        if self.options.keep_upsample_masks:
            for u, slot in enumerate(out.frames.tolist()):
                self._upmasks[ids[slot]] = out.upmask[u].clone()
        eta = out.eta[torch.searchsorted(out.frames, ii_dev)]
        like = {"dtype": coords.dtype, "device": coords.device}
        return Correspondences(targets.to(**like), out.weight.to(**like),
                               (self.options.damping_scale * eta).to(**like))

    def upsample_mask(self, frame_id: int) -> Tensor | None:
        """Convex-upsampling logits ``(576, h, w)`` of input frame ``frame_id`` from the latest
        update in which it was a source frame (``None`` if never); use with
        :func:`lgu_recon.model.update.upsample_disparity`."""
        return self._upmasks.get(int(frame_id))


def volume_bytes(h: int, w: int, itemsize: int) -> int:
    """Bytes of one edge's all-pairs pyramid on an ``h x w`` grid (levels pool the target side)."""
    return sum(h * w * (h >> l) * (w >> l) for l in range(LEVELS)) * itemsize


def on_the_fly_bytes(h: int, w: int, itemsize: int) -> int:
    """Bytes of one edge's on-the-fly state: the source features and the target feature pyramid."""
    return FEATURE_DIM * (h * w + sum((h >> l) * (w >> l) for l in range(LEVELS))) * itemsize


def edge_state_bytes(network: DroidNet, h: int, w: int, *, on_the_fly: bool, itemsize: int,
                     volume_itemsize: int) -> int:
    """Bytes one edge keeps on an ``h x w`` grid: hidden state and target, the volume pyramid (or
    the on-the-fly features), and for LGU the two offset levels and the Gaussian parameters."""
    hw = h * w
    n = (HIDDEN + 2) * hw * itemsize
    n += on_the_fly_bytes(h, w, itemsize) if on_the_fly else volume_bytes(h, w, volume_itemsize)
    if network.variant == "lgu":
        n += 2 * hw * (2 * RADIUS + 1) ** 2 * 2 * itemsize
        if not on_the_fly:
            n += 4 * hw * itemsize
            if network.options.lgu.theta_source == "original":
                n += hw * (h >> 1) * (w >> 1) * volume_itemsize
    return n


def load_network_matcher(kind: str, weights: str | Path | None, *,
                         options: NetworkMatcherOptions = NetworkMatcherOptions(),
                         device: torch.device | str = "cpu",
                         dtype: torch.dtype = torch.float32) -> NetworkMatcher:
    """The ``droid`` or ``lgu`` matcher with weights from ``weights`` (droid.pth or an LGU file),
    an LGU network under the rules the file was trained with (``options.lgu_semantics``,
    :func:`~lgu_recon.model.checkpoints.resolve_semantics`)."""
    if kind not in ("droid", "lgu"):
        raise InputError(f"unknown network matcher {kind!r}; use 'droid' or 'lgu'")
    if weights is None:
        raise InputError(f"the {kind!r} matcher needs network weights: pass --weights FILE; {WEIGHTS_HELP}")
    sd = load_checkpoint(weights)
    layout = detect_layout(sd)
    semantics = resolve_semantics(weights, layout, options.lgu_semantics) if kind == "lgu" else None
    network = network_from_state_dict(sd, NetworkOptions(variant=kind, lgu=semantics.lgu if semantics
                                                         else LGUOptions()), source=str(weights))
    checkpoint = {"weights": str(weights), "layout": layout, **(semantics.report() if semantics else {})}
    return NetworkMatcher(network, options, device=device, dtype=dtype, checkpoint=checkpoint)
