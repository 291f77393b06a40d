"""Compiled twins of the reference ops (``csrc/``): lazy build, and the dispatch between them.

The plain-torch functions stay the definition of each op; the C++ (CPU) and CUDA builds compute
the same function and are used when they are built and the tensors' device matches, else the
reference runs.  Nothing is compiled at import: the first call of an op that could use an
extension builds it with :func:`torch.utils.cpp_extension.load` into a cache folder
(``$LGU_RECON_EXT_DIR`` or ``~/.cache/lgu_recon``, one folder per source hash, reused by later
processes).  When there is no compiler or the build fails, the reference runs and one warning
per process says so.

Environment:

* ``LGU_RECON_EXT=0``: never build or use an extension (the reference everywhere, no warning).
* ``LGU_RECON_CUDA=0`` / ``1``: never build the CUDA ops / try them even without a visible GPU
  (default: when torch has CUDA and a device is visible).
* ``LGU_RECON_EXT_DIR``: the cache folder.  ``LGU_RECON_EXT_VERBOSE=1``: show the compiler.

Ops (the reference each one computes):

================  =================================================================
``induced_flow``  :func:`lgu_recon.geometry.projective.induced_flow` (frame distance)
``depth_filter``  :func:`lgu_recon.recon.filter.depth_filter`
``corr_lookup``   :func:`lgu_recon.ops.correlation.lookup` / ``sample_volume`` of
                  ``sample_points`` (plain and deformable), forward and backward
``corr_features``  :func:`lgu_recon.ops.correlation.lookup_on_the_fly` / ``sample_features``
                  of ``sample_points`` (on-the-fly correlation), forward and backward
``gaussian_mask``  :func:`lgu_recon.ops.correlation.gaussian_mask`, forward and backward
``ba_linearize``  ``lgu_recon.ops.ba._linearize`` (per-edge normal-equation pieces)
``ba_schur``      one Gauss-Newton system of ``lgu_recon.ops.ba.dense_ba`` with the depths
                  eliminated (``ba._linearize``, ``_pose_system`` and the Schur complement of
                  ``_schur_step`` in one pass) and its depth back-substitution (the pose
                  solve stays in torch)
================  =================================================================
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import platform
import shutil
import sys
import threading
import time
import warnings
from pathlib import Path

import torch

from ..geometry import projective, se3

Tensor = torch.Tensor

OPS = ("induced_flow", "depth_filter", "corr_lookup", "corr_features", "gaussian_mask",
       "ba_linearize", "ba_schur")
KINDS = ("cpu", "cuda")
_ENTRY = {"induced_flow": "induced_flow", "depth_filter": "depth_filter",
          "corr_lookup": "corr_lookup_forward", "corr_features": "corr_features_forward",
          "gaussian_mask": "gaussian_mask_forward", "ba_linearize": "ba_linearize",
          "ba_schur": "ba_assemble"}
"""The function of each op in a built module: a kind whose module lacks it runs the reference
(the CUDA build has no ``ba_schur``: on a GPU the reference's batched products are the
kernels)."""
_FLOAT = (torch.float32, torch.float64)

_log = logging.getLogger("lgu_recon.ext")
_lock = threading.RLock()
_modules: dict[str, object | None] = {}  # kind -> built module, or None when it cannot be built
_reasons: dict[str, str] = {}  # kind -> why it is not built
_build_seconds: dict[str, float] = {}
_warned: set[str] = set()
_local = threading.local()


class ExtensionUnavailable(RuntimeError):
    """An extension cannot be built here (no compiler, no CUDA, a build error, disabled)."""


# -- switches -------------------------------------------------------------------------------

def _flag(name: str) -> bool | None:
    v = os.environ.get(name)
    if v is None or v == "":
        return None
    return v.strip().lower() not in ("0", "false", "no", "off")


def enabled() -> bool:
    """Whether extensions may be used at all (``LGU_RECON_EXT`` is not ``0``)."""
    return _flag("LGU_RECON_EXT") is not False


@contextlib.contextmanager
def reference_only():
    """Within this block (this thread), every op runs its torch reference."""
    depth = getattr(_local, "ref", 0)
    _local.ref = depth + 1
    try:
        yield
    finally:
        _local.ref = depth


def _forced_reference() -> bool:
    return getattr(_local, "ref", 0) > 0


# -- sources and build ----------------------------------------------------------------------

def csrc_dir() -> Path | None:
    """The folder with the C++/CUDA sources (the repository's ``csrc/``, or a copy shipped in
    the package as ``lgu_recon/csrc``), or None."""
    here = Path(__file__).resolve()
    for cand in (here.parents[2] / "csrc", here.parents[1] / "csrc"):
        if (cand / "cpu" / "ops.cpp").is_file():
            return cand
    return None


def _sources(kind: str, root: Path) -> tuple[list[Path], list[Path]]:
    """(compiled sources, headers) of one kind."""
    headers = sorted((root / "include").rglob("*.h"))
    if kind == "cpu":
        return sorted((root / "cpu").glob("*.cpp")), headers + sorted((root / "cpu").glob("*.h"))
    return [root / "cuda" / "ops_cuda.cpp", root / "cuda" / "kernels.cu"], headers + sorted(
        (root / "cuda").glob("*.h"))


_CFLAGS = ["-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-fno-trapping-math"]
"""``-march=native``: the build is per machine (the cache key holds the CPU's identity), so it may
use the host's vector units (AVX2/AVX-512 and FMA; the BA linearisation is 2-3x faster)."""
_LDFLAGS = ["-fopenmp"]
_CUDA_CFLAGS = ["-O3"]


def cache_dir() -> Path:
    """Where built extensions are kept."""
    env = os.environ.get("LGU_RECON_EXT_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "lgu_recon"


def _cpu_identity() -> str:
    """The host CPU's model and instruction-set flags (a cache shared by different machines
    must not hand one a build for another's ``-march=native``)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.machine() + " " + platform.processor()
    keep = [ln for ln in lines if ln.startswith(("model name", "flags", "Features", "CPU part"))]
    return "\n".join(dict.fromkeys(keep))  # one copy per distinct line (every core repeats them)


def _digest(kind: str, files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    h.update(repr((kind, torch.__version__, torch.version.cuda, sys.version_info[:2], _CFLAGS,
                   _LDFLAGS, _CUDA_CFLAGS, os.environ.get("TORCH_CUDA_ARCH_LIST"),
                   _cpu_identity() if kind == "cpu" else None)).encode())
    return h.hexdigest()[:12]


def _cuda_wanted() -> str | None:
    """None when the CUDA ops may be built, else why not."""
    flag = _flag("LGU_RECON_CUDA")
    if flag is False:
        return "LGU_RECON_CUDA=0"
    if torch.version.cuda is None:
        return f"torch {torch.__version__} has no CUDA"
    if flag is None and not torch.cuda.is_available():
        return "no CUDA device visible (LGU_RECON_CUDA=1 builds anyway)"
    return None


def _build(kind: str):
    if not enabled():
        raise ExtensionUnavailable("disabled by LGU_RECON_EXT=0")
    root = csrc_dir()
    if root is None:
        raise ExtensionUnavailable("the csrc/ sources are not installed")
    if kind == "cuda":
        why = _cuda_wanted()
        if why:
            raise ExtensionUnavailable(why)
    from torch.utils import cpp_extension

    cxx = os.environ.get("CXX", "c++")
    if shutil.which(cxx) is None:
        raise ExtensionUnavailable(f"no C++ compiler ({cxx!r} not found)")
    if not cpp_extension.is_ninja_available():
        raise ExtensionUnavailable("ninja not found (pip install ninja)")
    if kind == "cuda" and cpp_extension.CUDA_HOME is None:
        raise ExtensionUnavailable("CUDA_HOME / nvcc not found")
    srcs, headers = _sources(kind, root)
    missing = [str(p) for p in srcs if not p.is_file()]
    if missing:
        raise ExtensionUnavailable(f"missing sources {missing}")
    digest = _digest(kind, srcs + headers)
    build_dir = cache_dir() / f"ext-{kind}-{digest}"
    build_dir.mkdir(parents=True, exist_ok=True)
    verbose = bool(_flag("LGU_RECON_EXT_VERBOSE"))
    _log.info("building the lgu_recon %s ops into %s (once per source version)", kind, build_dir)
    t0 = time.perf_counter()
    try:
        mod = cpp_extension.load(
            name=f"lgu_recon_{kind}_{digest}", sources=[str(p) for p in srcs],
            extra_include_paths=[str(root / "include")], extra_cflags=_CFLAGS,
            extra_ldflags=_LDFLAGS, extra_cuda_cflags=_CUDA_CFLAGS,
            build_directory=str(build_dir), verbose=verbose, with_cuda=(kind == "cuda"))
    except Exception as e:  # compiler errors come as RuntimeError / CalledProcessError
        log = build_dir / "build-error.log"
        text = f"{type(e).__name__}: {e}\n{getattr(e, 'output', '') or ''}"
        try:
            log.write_text(text)
        except OSError:
            pass
        last = [ln for ln in str(e).splitlines() if ln.strip()]
        raise ExtensionUnavailable(f"build failed ({last[-1][:200] if last else e!r}; log: {log})")
    _build_seconds[kind] = time.perf_counter() - t0
    return mod


def module(kind: str = "cpu"):
    """The built extension of ``kind`` (``"cpu"`` or ``"cuda"``), building it on first use;
    raises :class:`ExtensionUnavailable` with the reason when it cannot be built."""
    if kind not in KINDS:
        raise ValueError(f"unknown extension kind {kind!r}")
    with _lock:
        if kind not in _modules:
            try:
                _modules[kind] = _build(kind)
            except ExtensionUnavailable as e:
                _modules[kind], _reasons[kind] = None, str(e)
                quiet = (not enabled()) or (kind == "cuda" and _cuda_wanted() is not None)
                if not quiet and kind not in _warned:
                    _warned.add(kind)
                    warnings.warn(f"lgu_recon: the compiled {kind} ops are not available "
                                  f"({e}); the torch reference ops run instead "
                                  "(LGU_RECON_EXT=0 silences this)", RuntimeWarning, stacklevel=3)
        mod = _modules[kind]
    if mod is None:
        raise ExtensionUnavailable(_reasons[kind])
    return mod


def build_seconds(kind: str = "cpu") -> float | None:
    """Wall time of this process's build (or load from the cache) of ``kind``, if it ran."""
    return _build_seconds.get(kind)


def _kind_of(device: torch.device) -> str | None:
    return device.type if device.type in KINDS else None


def _module_for(*tensors: Tensor):
    """The extension for these tensors (same device, float32/float64), or None."""
    if not enabled() or _forced_reference():
        return None
    dev = tensors[0].device
    if any(t.device != dev for t in tensors[1:]):
        return None
    if tensors[0].dtype not in _FLOAT:
        return None
    kind = _kind_of(dev)
    if kind is None:
        return None
    try:
        return module(kind)
    except ExtensionUnavailable:
        return None


def use(op: str, *tensors: Tensor) -> bool:
    """Whether ``op`` runs compiled for these tensors (else the caller runs the reference)."""
    if op not in OPS:
        raise ValueError(f"unknown op {op!r}")
    mod = _module_for(*tensors)
    return mod is not None and hasattr(mod, _ENTRY[op])


def implementations(build: bool = True) -> dict[str, str]:
    """For each op, which implementation runs per device kind, e.g.
    ``{"induced_flow": "cpu: C++ extension; cuda: reference (torch ... has no CUDA)", ...}``
    (for ``lgu-recon doctor``).  ``build``: build the extensions first if needed."""
    states = {}
    for kind in KINDS:
        if _forced_reference() or not enabled():
            states[kind] = "reference (LGU_RECON_EXT=0)" if not enabled() else "reference"
            continue
        if build:
            try:
                module(kind)
            except ExtensionUnavailable:
                pass
        why = _cuda_wanted() if kind == "cuda" else None
        if _modules.get(kind) is not None:
            states[kind] = "C++ extension" if kind == "cpu" else "CUDA extension"
        elif kind in _reasons or why:
            states[kind] = f"reference ({_reasons.get(kind) or why})"
        else:
            states[kind] = "reference (extension not built yet)"
    out = {}
    for op in OPS:
        per_kind = dict(states)
        for kind, mod in _modules.items():
            if mod is not None and not hasattr(mod, _ENTRY[op]):
                per_kind[kind] = "reference (no kernel in this build)"
        out[op] = "; ".join(f"{k}: {v}" for k, v in per_kind.items())
    return out


# -- the ops --------------------------------------------------------------------------------

def _edge_transforms(poses: Tensor, ii: Tensor, jj: Tensor, dtype) -> tuple[Tensor, Tensor]:
    """``G_ij = G_j G_i^-1`` by the reference se3 (in the poses' dtype) -> (``(E, 12)`` packed
    ``[R row-major, t]`` in ``dtype``, ``Gij (E, 7)``)."""
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
    R = se3.quat_to_matrix(Gij[:, 3:])
    G = torch.cat([R.reshape(-1, 9), Gij[:, :3]], dim=1).to(dtype).contiguous()
    return G, Gij


def induced_flow(poses: Tensor, disps: Tensor, intrinsics: Tensor, ii: Tensor, jj: Tensor,
                 *, beta: float = 0.5) -> Tensor:
    """:func:`lgu_recon.geometry.projective.induced_flow`, compiled when available: the mean
    induced flow ``(E,)`` of edges ``i -> j`` (1000 below 75% valid pixels)."""
    mod = _module_for(disps, poses, intrinsics)
    if mod is None or disps.dim() != 3 or intrinsics.numel() != 4:
        return projective.induced_flow(poses, disps, intrinsics, ii, jj, beta=beta)
    ii = ii.to(device=disps.device, dtype=torch.long)
    jj = jj.to(device=disps.device, dtype=torch.long)
    G, _ = _edge_transforms(poses, ii, jj, disps.dtype)
    return mod.induced_flow(G, disps.contiguous(), intrinsics.to(disps.dtype).reshape(4).contiguous(),
                            ii.contiguous(), float(beta))


def depth_filter(poses_w2c: Tensor, disps: Tensor, intrinsics: Tensor,
                 offsets: tuple[int, ...] | None = None, thresh: float = 0.02,
                 chunk: int = 8) -> Tensor:
    """:func:`lgu_recon.recon.filter.depth_filter`, compiled when available: the count
    ``(K, H, W)`` int32 of agreeing neighbour keyframes per pixel (``chunk`` only matters for
    the reference)."""
    from ..recon import filter as ref

    if offsets is None:
        offsets = ref.SYMMETRIC_OFFSETS
    mod = _module_for(disps, poses_w2c, intrinsics)
    if mod is None or disps.dim() != 3 or intrinsics.numel() != 4:
        return ref.depth_filter(poses_w2c, disps, intrinsics, offsets, thresh, chunk)
    K = disps.shape[0]
    ii, jj = ref.neighbour_edges(K, tuple(offsets), disps.device)
    order = torch.argsort(ii, stable=True)
    ii, jj = ii[order], jj[order]
    G, _ = _edge_transforms(poses_w2c, ii, jj, disps.dtype)
    start = torch.zeros(K + 1, dtype=torch.long, device=disps.device)
    start[1:] = torch.cumsum(torch.bincount(ii, minlength=K), 0)
    return mod.depth_filter(G, disps.contiguous(), intrinsics.to(disps.dtype).reshape(4).contiguous(),
                            start, jj.contiguous(), float(thresh))


class _CorrLookup(torch.autograd.Function):
    """Window lookup of a correlation volume; gradients to the volume, coords and offsets."""

    @staticmethod
    def forward(ctx, volume, coords, offsets, radius, level, top_left):
        mod = _module_for(volume)
        off = offsets.contiguous() if offsets is not None else volume.new_empty(0)
        ctx.save_for_backward(volume, coords, off)
        ctx.cfg = (mod, radius, level, top_left, offsets is not None)
        return mod.corr_lookup_forward(volume, coords, off, radius, level, top_left)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        volume, coords, off = ctx.saved_tensors
        mod, radius, level, top_left, has_off = ctx.cfg
        nv, nc, no = ctx.needs_input_grad[:3]
        no = bool(no and has_off)
        gv, gc, go = mod.corr_lookup_backward(volume, coords, off, grad.contiguous(), radius,
                                              level, top_left, bool(nv), bool(nc), no)
        return (gv if nv else None, gc if nc else None, go if no else None, None, None, None)


def sample_window(volume: Tensor, coords: Tensor, radius: int, level: int = 0,
                  offsets: Tensor | None = None, border: str = "corner") -> Tensor:
    """``sample_volume(volume, sample_points(coords, radius, level, offsets), border)`` ->
    ``(N, h, w, (2r+1)^2)``, compiled when available (differentiable in all three tensors).

    ``volume (N, h, w, H_l, W_l)``, ``coords (N, h, w, 2)`` level-0 pixels, ``offsets``
    ``(N, h, w, 2r+1, 2r+1, 2)`` or None; see :mod:`lgu_recon.ops.correlation`.
    """
    from . import correlation as ref

    if border not in ("corner", "top_left"):
        raise ValueError(f"unknown border rule {border!r}; use 'corner' or 'top_left'")
    tensors = [volume, coords] + ([offsets] if offsets is not None else [])
    mod = _module_for(*tensors)
    if (mod is None or any(t.dtype != volume.dtype for t in tensors) or volume.dim() != 5
            or coords.shape != (*volume.shape[:3], 2)):
        return ref.sample_volume(volume, ref.sample_points(coords, radius, level, offsets), border)
    return _CorrLookup.apply(volume.contiguous(), coords.contiguous(), offsets, int(radius),
                             int(level), border == "top_left")


def lookup(pyramid: list[Tensor], coords: Tensor, radius: int = 3,
           offsets: list[Tensor | None] | None = None, border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.lookup` (same arguments, same ``(N, L*K, h, w)``
    result), each level through :func:`sample_window`."""
    out = []
    for level, vol in enumerate(pyramid):
        off = offsets[level] if offsets is not None else None
        out.append(sample_window(vol, coords, radius, level, off, border).permute(0, 3, 1, 2))
    return torch.cat(out, dim=1)


def window_variance(volume: Tensor, coords: Tensor, radius: int, level: int,
                    border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.window_variance` through :func:`sample_window`."""
    return sample_window(volume, coords, radius, level, None, border).var(dim=-1)


class _CorrFeatures(torch.autograd.Function):
    """On-the-fly correlation window from channels-last features; gradients to both feature
    maps, the coords and the offsets."""

    @staticmethod
    def forward(ctx, f1, f2, coords, offsets, radius, level, top_left):
        mod = _module_for(f1)
        off = offsets.contiguous() if offsets is not None else f1.new_empty(0)
        ctx.save_for_backward(f1, f2, coords, off)
        ctx.cfg = (mod, radius, level, top_left, offsets is not None)
        return mod.corr_features_forward(f1, f2, coords, off, radius, level, top_left)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        f1, f2, coords, off = ctx.saved_tensors
        mod, radius, level, top_left, has_off = ctx.cfg
        n1, n2, nc, no = (bool(x) for x in ctx.needs_input_grad[:4])
        no = no and has_off
        g1, g2, gc, go = mod.corr_features_backward(f1, f2, coords, off, grad.contiguous(),
                                                    radius, level, top_left, n1, n2, nc, no)
        return (g1 if n1 else None, g2 if n2 else None, gc if nc else None, go if no else None,
                None, None, None)


def sample_features_window(fmap1: Tensor, fmap2: Tensor, coords: Tensor, radius: int,
                           level: int = 0, offsets: Tensor | None = None,
                           border: str = "corner") -> Tensor:
    """``sample_features(fmap1, fmap2, sample_points(coords, radius, level, offsets), border)``
    -> ``(N, h, w, (2r+1)^2)``, compiled when available (differentiable in all four tensors).

    ``fmap1 (N, C, h, w)`` and ``fmap2 (N, C, H_l, W_l)`` already scaled (see
    :func:`lgu_recon.ops.correlation.feature_pyramid`), ``coords (N, h, w, 2)`` level-0
    pixels, ``offsets (N, h, w, 2r+1, 2r+1, 2)`` or None.  The extension reads the features
    channels last (one contiguous vector per pixel) and never forms a volume: memory is the
    output's.
    """
    from . import correlation as ref

    if border not in ("corner", "top_left"):
        raise ValueError(f"unknown border rule {border!r}; use 'corner' or 'top_left'")
    tensors = [fmap1, fmap2, coords] + ([offsets] if offsets is not None else [])
    mod = _module_for(*tensors)
    if (mod is None or any(t.dtype != fmap1.dtype for t in tensors) or fmap1.dim() != 4
            or fmap2.dim() != 4 or fmap2.shape[:2] != fmap1.shape[:2]
            or coords.shape != (fmap1.shape[0], *fmap1.shape[2:], 2)):
        return ref.sample_features(fmap1, fmap2, ref.sample_points(coords, radius, level, offsets),
                                   border)
    f1 = fmap1.permute(0, 2, 3, 1).contiguous()
    f2 = fmap2.permute(0, 2, 3, 1).contiguous()
    return _CorrFeatures.apply(f1, f2, coords.contiguous(), offsets, int(radius), int(level),
                               border == "top_left")


def lookup_on_the_fly(fmap1: Tensor, pyramid: list[Tensor], coords: Tensor, radius: int = 3,
                      offsets: list[Tensor | None] | None = None, border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.lookup_on_the_fly` (same arguments and result), each
    level through :func:`sample_features_window`."""
    from . import correlation as ref

    f1 = fmap1 / ref.FEATURE_SCALE
    out = []
    for level, f2 in enumerate(pyramid):
        off = offsets[level] if offsets is not None else None
        out.append(sample_features_window(f1, f2, coords, radius, level, off, border).permute(0, 3, 1, 2))
    return torch.cat(out, dim=1)


def window_variance_on_the_fly(fmap1: Tensor, fmap2_level: Tensor, coords: Tensor, radius: int,
                               level: int, border: str = "corner") -> Tensor:
    """:func:`lgu_recon.ops.correlation.window_variance_on_the_fly` through
    :func:`sample_features_window`."""
    from . import correlation as ref

    return sample_features_window(fmap1 / ref.FEATURE_SCALE, fmap2_level, coords, radius, level,
                                  None, border).var(dim=-1)


class _GaussianMask(torch.autograd.Function):
    """LGU's Gaussian mask; gradients to the volume, the means and the variances."""

    @staticmethod
    def forward(ctx, volume, mean, cov, radius, strength, two_pi):
        mod = _module_for(volume)
        ctx.save_for_backward(volume, mean, cov)
        ctx.cfg = (mod, radius, strength, two_pi)
        return mod.gaussian_mask_forward(volume, mean, cov, radius, strength, two_pi)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        volume, mean, cov = ctx.saved_tensors
        mod, radius, strength, two_pi = ctx.cfg
        nv, nm, nc = (bool(x) for x in ctx.needs_input_grad[:3])
        gv, gm, gc = mod.gaussian_mask_backward(volume, mean, cov, grad.contiguous(), radius,
                                                strength, two_pi, nv, nm or nc)
        return gv if nv else None, gm if nm else None, gc if nc else None, None, None, None


def gaussian_mask(volume: Tensor, mean: Tensor, cov: Tensor, *, radius: int = 4,
                  strength: float = 3.0, two_pi: float = 6.28) -> Tensor:
    """:func:`lgu_recon.ops.correlation.gaussian_mask` (same arguments and result), compiled
    when available: only the ``(2r+1)^2`` window of each slice is computed, and no mask tensor
    of the volume's size is formed (the reference's is, forward and backward)."""
    from . import correlation as ref

    tensors = [volume, mean, cov]
    mod = _module_for(*tensors)
    if (mod is None or any(t.dtype != volume.dtype for t in tensors) or volume.dim() != 5
            or mean.shape != (*volume.shape[:3], 2) or cov.shape != mean.shape):
        return ref.gaussian_mask(volume, mean, cov, radius=radius, strength=strength,
                                 two_pi=two_pi)
    return _GaussianMask.apply(volume.contiguous(), mean.contiguous(), cov.contiguous(),
                               int(radius), float(strength), float(two_pi))


def ba_linearize(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                 weights: Tensor, ii: Tensor, jj: Tensor, huber: float | None, depth: bool):
    """The pieces of ``lgu_recon.ops.ba._Linearization`` ``(Ad, Hjj, gj, Eij, Cz, bz)``
    computed by the extension (the per-depth ones None unless ``depth``).

    Inputs as ``_linearize`` takes them: ``targets``/``weights`` planar ``(E, 2, h*w)``,
    ``intrinsics (1 or E, 4)``, ``ii``/``jj (E,)``.  Call only where :func:`use` said yes
    for ``("ba_linearize", disps)``.
    """
    mod = _module_for(disps, poses, targets, weights)
    if mod is None:
        raise ExtensionUnavailable("ba_linearize: no extension for these tensors")
    dtype = disps.dtype
    G, Gij = _edge_transforms(poses, ii, jj, dtype)
    Hjj, gj, Eij, Cz, bz = mod.ba_linearize(
        G, disps.contiguous(), intrinsics.reshape(-1, 4).to(dtype).contiguous(),
        targets.to(dtype).contiguous(), weights.to(dtype).contiguous(),
        ii.to(device=disps.device, dtype=torch.long).contiguous(),
        -1.0 if huber is None else float(huber), bool(depth))
    Ad = se3.adjoint(Gij.double())
    if not depth:
        return Ad, Hjj, gj, None, None, None
    return Ad, Hjj, gj, Eij, Cz, bz


def ba_assemble(poses: Tensor, disps: Tensor, intrinsics: Tensor, targets: Tensor,
                weights: Tensor, eta: Tensor, disps_sens: Tensor | None, ii: Tensor, jj: Tensor,
                kidx: Tensor, kx: Tensor, pi: Tensor, pj: Tensor, pk: Tensor, F: int,
                huber: float | None, sensor_weight: float, depth: bool,
                reuse: Tensor | None = None):
    """One Gauss-Newton system of ``ops.ba.dense_ba`` with the depths eliminated:
    ``(S (6F, 6F), rhs (6F,), Ad (E, 6, 6), Eij (E, 6, hw), Q (K, hw), bz (K, hw))``, float64
    for the first three, where ``S = H - E C^-1 E^T``, ``rhs = v - E C^-1 bz``,
    ``Q = C^-1`` (damping and sensor prior included); without ``depth`` (motion only) just
    ``H`` and ``v`` (the last three None).

    Inputs as ``dense_ba`` takes them (``targets``/``weights (E, h, w, 2)``, ``eta`` and
    ``disps_sens (P, h, w)``), plus the depth frame of each edge ``kidx (E,)``, the frame of each
    depth frame ``kx (K,)`` and the window indices of the poses (``F`` where fixed) ``pi, pj
    (E,)``, ``pk (K,)``.  ``reuse``: the ``Eij`` of an earlier call, overwritten instead of a new
    buffer (fresh large buffers page-fault).  Call only where :func:`use` said yes for
    ``("ba_schur", disps)``.
    """
    mod = _module_for(disps, poses, targets, weights)
    if mod is None or not hasattr(mod, "ba_assemble"):
        raise ExtensionUnavailable("ba_schur: no extension for these tensors")
    dtype = disps.dtype
    G, Gij = _edge_transforms(poses, ii, jj, dtype)
    Ad = se3.adjoint(Gij.double()).contiguous()
    long = dict(device=disps.device, dtype=torch.long)
    sens = disps.new_empty(0) if disps_sens is None else disps_sens.to(dtype).contiguous()
    S, rhs, Eij, Q, bz = mod.ba_assemble(
        G, Ad, disps.contiguous(), intrinsics.reshape(-1, 4).to(dtype).contiguous(),
        targets.to(dtype).contiguous(), weights.to(dtype).contiguous(),
        kidx.to(**long).contiguous(), kx.to(**long).contiguous(),
        eta.to(dtype).expand_as(disps).contiguous(), sens, float(sensor_weight),
        -1.0 if huber is None else float(huber), pi.to(**long).contiguous(),
        pj.to(**long).contiguous(), pk.to(**long).contiguous(), int(F), bool(depth),
        disps.new_empty(0) if reuse is None else reuse)
    if not depth:
        return S, rhs, Ad, None, None, None
    return S, rhs, Ad, Eij, Q, bz


def ba_backsub(dx: Tensor, Ad: Tensor, Eij: Tensor, Q: Tensor, bz: Tensor, kidx: Tensor,
               pi: Tensor, pj: Tensor, pk: Tensor, F: int) -> Tensor:
    """Depth steps ``(K, hw)``: ``C^-1 (bz - E^T dx)`` for the pose step ``dx (F, 6)``
    (float64; fixed poses step 0); other arguments as :func:`ba_assemble` takes and
    returns them."""
    mod = _module_for(Ad)
    if mod is None or not hasattr(mod, "ba_backsub"):
        raise ExtensionUnavailable("ba_schur: no extension for these tensors")
    long = dict(device=Ad.device, dtype=torch.long)
    return mod.ba_backsub(dx.double().contiguous(), Ad.contiguous(), Eij.contiguous(),
                          Q.contiguous(), bz.contiguous(), kidx.to(**long).contiguous(),
                          pi.to(**long).contiguous(), pj.to(**long).contiguous(),
                          pk.to(**long).contiguous(), int(F))
