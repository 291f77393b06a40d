"""The build and cache of ``csrc/`` (the compiled twins of the reference ops), and the dispatch
between compiled and reference.

The plain-torch functions stay the definition of each op; the C++ (CPU) and CUDA builds compute
the same function and are used when they are built and the tensors' device matches, else the
reference runs.  Nothing is compiled at import: the first call of an op that could use an
extension builds it with :func:`torch.utils.cpp_extension.load` into a cache folder
(``$LGU_RECON_EXT_DIR`` or ``~/.cache/lgu_recon``, one folder per source hash, reused by later
processes and by other checkouts of the same sources: the build compiles copies of them kept in
the folder).  When there is no compiler or the build fails, the reference runs and one warning
per process says so.

Environment:

* ``LGU_RECON_EXT=0``: never build or use an extension (the reference everywhere, no warning).
* ``LGU_RECON_CUDA=0`` / ``1``: never build the CUDA ops / try them even without a visible GPU
  (default: when torch has CUDA and a device is visible).
* ``LGU_RECON_EXT_DIR``: the cache folder.  ``LGU_RECON_EXT_VERBOSE=1``: show the compiler.

Ops: each reference module ``X`` has its compiled twins, same names and signatures, in ``X_ext``
next to it:

================  =================================================================
``induced_flow``  :func:`lgu_recon.geometry.projective.induced_flow` (frame distance);
                  twin in :mod:`lgu_recon.ops.projective_ext`
``depth_filter``  :func:`lgu_recon.ops.depth_filter.depth_filter`; twin in
                  :mod:`lgu_recon.ops.depth_filter_ext`
``corr_lookup``   :func:`lgu_recon.ops.correlation.lookup` / ``sample_volume`` of
                  ``sample_points`` (plain and deformable), forward and backward
``corr_features``  :func:`lgu_recon.ops.correlation.lookup_on_the_fly` / ``sample_features``
                  of ``sample_points`` (on-the-fly correlation), forward and backward
``gaussian_mask``  :func:`lgu_recon.ops.correlation.gaussian_mask`, forward and backward
                  (these three: twins in :mod:`lgu_recon.ops.correlation_ext`)
``ba_linearize``  ``lgu_recon.ops.ba._linearize`` (per-edge normal-equation pieces)
``ba_schur``      one Gauss-Newton system of ``lgu_recon.ops.ba.dense_ba`` with the depths
                  eliminated (``ba._linearize``, ``_pose_system`` and the Schur complement of
                  ``_schur_step`` in one pass; on the CPU also ``calibrating_ba``'s, bordered
                  by the free focals) and its depth back-substitution (the pose solve stays
                  in torch); both twins in :mod:`lgu_recon.ops.ba_ext`
``point_to_plane``  :func:`lgu_recon.ops.point_to_plane.linearize` (the RGB-D depth term's
                  pieces; CPU only); twin in :mod:`lgu_recon.ops.point_to_plane_ext`
``lattice_interp``  :func:`lgu_recon.ops.lattice.interpolate` (the tracks' warp field; CPU
                  only); twin in :mod:`lgu_recon.ops.lattice_ext`
================  =================================================================
"""

from __future__ import annotations

import contextlib
import fcntl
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

from ..geometry import se3

Tensor = torch.Tensor

OPS = ("induced_flow", "depth_filter", "corr_lookup", "corr_features", "gaussian_mask",
       "ba_linearize", "ba_schur", "point_to_plane", "lattice_interp")
KINDS = ("cpu", "cuda")
_ENTRY = {"induced_flow": "induced_flow", "depth_filter": "depth_filter",
          "corr_lookup": "corr_lookup_forward", "corr_features": "corr_features_forward",
          "gaussian_mask": "gaussian_mask_forward", "ba_linearize": "ba_linearize",
          "ba_schur": "ba_assemble", "point_to_plane": "p2p_linearize",
          "lattice_interp": "lattice_interp"}
"""The function of each op in a built module: a kind whose module lacks it runs the reference
(the CUDA build has no ``ba_schur``, ``point_to_plane`` nor ``lattice_interp``: on a GPU the
reference's batched products are the kernels, and the tracks that use the last run on the CPU)."""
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


@contextlib.contextmanager
def _build_lock(build_dir: Path):
    """Hold an OS lock on ``build_dir`` (released by the kernel if this process dies) while torch
    builds there.  torch's own lock is a file that a killed build leaves behind, after which every
    later build waits for it forever; under our lock no other build can be running, so such a
    file is stale and is removed."""
    with open(build_dir / ".build.flock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        stale = build_dir / "lock"
        if stale.exists():
            _log.warning("removing %s, left by a build that was killed", stale)
            stale.unlink(missing_ok=True)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _staged(files: list[Path], root: Path, dest: Path) -> list[Path]:
    """Copies under ``dest`` of ``files`` (below ``root``), written where missing: a build from
    them names the same paths from whichever checkout it came, so torch's ``build.ninja``, which
    lists the source paths, does not change (and rebuild everything) between two checkouts of the
    same sources sharing the cache."""
    out = []
    for f in files:
        target = dest / f.relative_to(root)
        if not target.is_file() or target.read_bytes() != f.read_bytes():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(f, target)
        out.append(target)
    return out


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
    name = f"lgu_recon_{kind}_{digest}"
    if (build_dir / f"{name}.so").is_file():
        _log.debug("loading the lgu_recon %s ops from %s", kind, build_dir)
    else:
        _log.info("building the lgu_recon %s ops into %s (once per source version)", kind, build_dir)
    t0 = time.perf_counter()
    try:
        with _build_lock(build_dir):
            staged = _staged(srcs + headers, root, build_dir / "src")[:len(srcs)]
            mod = cpp_extension.load(
                name=name, sources=[str(p) for p in staged],
                # copies: torch appends its libraries to extra_ldflags in place, which changed
                # the digest (and flags) of any later build in the process
                extra_include_paths=[str(build_dir / "src" / "include")],
                extra_cflags=list(_CFLAGS), extra_ldflags=list(_LDFLAGS),
                extra_cuda_cflags=list(_CUDA_CFLAGS),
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


def module_for(*tensors: Tensor):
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
    mod = module_for(*tensors)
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



def edge_transforms(poses: Tensor, ii: Tensor, jj: Tensor, dtype) -> tuple[Tensor, Tensor]:
    """``G_ij = G_j G_i^-1`` by the reference se3 (in the poses' dtype) -> (``(E, 12)`` packed
    ``[R row-major, t]`` in ``dtype``, ``Gij (E, 7)``)."""
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
    R = se3.quat_to_matrix(Gij[:, 3:])
    G = torch.cat([R.reshape(-1, 9), Gij[:, :3]], dim=1).to(dtype).contiguous()
    return G, Gij

