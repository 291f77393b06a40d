"""Speed of the dense BA reference path on CPU (``python benchmarks/ba_speed.py``).

Builds synthetic KITTI-like problems on a 30x100 grid (forward motion, exact reprojections plus
noise as targets, random confidences, perturbed poses and depths, float32) and times
``projective_transform(jacobian=True)`` and ``dense_ba(iters=2)``:

* ``frontend``: 25 frames, 90 edges (|i-j| <= 3 plus a few longer ones), poses 1..24 free;
* ``global``: 150 frames, 700 edges (|i-j| <= 2 plus random longer ones), poses 1..149 free.

Prints a markdown table (best of ``--reps`` wall-clock times; the global case uses half as
many); for ``dense_ba`` also the peak-RSS growth of one call, measured in a fresh child process
that loads the saved problem (the RSS sampled by a thread during the call, minus the RSS before
it; torch allocations are invisible to tracemalloc).  With 2 threads the timings are only
meaningful when nothing else runs on the machine: a busy core stalls every parallel op.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import replace

import torch

from timing import best_ms  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from lgu_recon.config.options import BAOptions
from lgu_recon.geometry import projective, se3
from lgu_recon.ops.ba import dense_ba

H, W = 30, 100
INTR = [90.0, 90.0, 49.5, 14.5]  # KITTI's 718 px focal length on the 1/8 grid


def make_edges(P: int, n_edges: int, near: int, n_long: int, gen: torch.Generator):
    """``n_edges`` directed edges: a random subset of ``1 <= |i-j| <= near`` plus ``n_long``
    longer ones (``near < |i-j| <= near + 5``)."""
    ii, jj = torch.meshgrid(torch.arange(P), torch.arange(P), indexing="ij")
    gap = (ii - jj).abs()
    m = (gap >= 1) & (gap <= near)
    ii_n, jj_n = ii[m], jj[m]
    n_near = min(n_edges - n_long, len(ii_n))
    pick = torch.randperm(len(ii_n), generator=gen)[:n_near]
    m = (gap > near) & (gap <= near + 5)
    ii_l, jj_l = ii[m], jj[m]
    pick_l = torch.randperm(len(ii_l), generator=gen)[:n_edges - n_near]
    ii = torch.cat([ii_n[pick], ii_l[pick_l]])
    jj = torch.cat([jj_n[pick], jj_l[pick_l]])
    order = torch.argsort(ii * P + jj)
    return ii[order], jj[order]


def make_problem(P: int = 25, n_edges: int = 90, near: int = 3, n_long: int = 6,
                 dtype: torch.dtype = torch.float32, seed: int = 0, h: int = H, w: int = W):
    """A synthetic BA problem; returns the keyword arguments of :func:`dense_ba` (no options)."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    xi = torch.zeros(P, 6, dtype=f64)
    xi[:, 2] = -0.4 * torch.arange(P, dtype=f64)  # driving forward 0.4 per keyframe
    xi[:, 0] = 0.05 * torch.randn(P, generator=g, dtype=f64).cumsum(0)
    xi[:, 3:] = 0.01 * torch.randn(P, 3, generator=g, dtype=f64).cumsum(0)
    poses = se3.exp(xi)
    depth = 3.0 + 27.0 * torch.rand(P, h, w, generator=g, dtype=f64)
    disps = 1.0 / depth
    intr = torch.tensor(INTR, dtype=f64)
    ii, jj = make_edges(P, n_edges, near, n_long, g)
    targets = projective.projective_transform(poses, disps, intr, ii, jj).coords
    targets = targets + 0.5 * torch.randn(targets.shape, generator=g, dtype=f64)
    weights = torch.rand(targets.shape, generator=g, dtype=f64)
    init_p = se3.retr(0.01 * torch.randn(P, 6, generator=g, dtype=f64), poses)
    init_p[0] = poses[0]
    init_d = disps * (1 + 0.1 * torch.randn(disps.shape, generator=g, dtype=f64))
    eta = 1e-3 * (1 + torch.rand(P, h, w, generator=g, dtype=f64))
    return dict(poses=init_p.to(dtype), disps=init_d.to(dtype), intrinsics=intr.to(dtype),
                targets=targets.to(dtype), weights=weights.to(dtype), eta=eta.to(dtype),
                ii=ii, jj=jj, t0=1, t1=P)


def frontend_problem(dtype=torch.float32, seed=0):
    return make_problem(25, 90, 3, 6, dtype, seed)


def global_problem(dtype=torch.float32, seed=0):
    return make_problem(150, 700, 2, 106, dtype, seed)


CASES = {"frontend": frontend_problem, "global": global_problem}


def _rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_growth_mib(fn) -> float:
    """Peak resident-memory growth (MiB) while ``fn()`` runs: the process RSS, sampled by a
    thread every 0.5 ms (torch allocations are invisible to tracemalloc, and ``ru_maxrss`` is a
    high-water mark that earlier, freed allocations may already have set)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)  # return freed heap memory to the OS
    except OSError:
        pass
    base = peak = _rss_mib()
    done = threading.Event()

    def sample():
        nonlocal peak
        while not done.is_set():
            peak = max(peak, _rss_mib())
            time.sleep(5e-4)

    t = threading.Thread(target=sample)
    t.start()
    try:
        fn()
    finally:
        done.set()
        t.join()
    return max(peak, _rss_mib()) - base


def _rss_growth(pb: dict, threads: int) -> float:
    """Peak-RSS growth (MiB) of one ``dense_ba(iters=2)`` call on ``pb``, measured in a fresh
    Python process that loads the saved problem (so that memory freed after building it is not
    reused unseen)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "problem.pt")
        torch.save(pb, path)
        out = subprocess.run([sys.executable, __file__, "--threads", str(threads),
                              "--mem-child", path],
                             check=True, capture_output=True, text=True).stdout
    return float(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--no-global", action="store_true", help="skip the 150-frame case")
    ap.add_argument("--mem-child", metavar="PROBLEM.pt", help=argparse.SUPPRESS)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    opts = BAOptions(iters=2)

    if args.mem_child:
        pb = torch.load(args.mem_child)
        dense_ba(**{**pb, "ii": pb["ii"][:1], "jj": pb["jj"][:1], "targets": pb["targets"][:1],
                    "weights": pb["weights"][:1]}, options=opts)  # warm up torch's lazy init
        print(f"{_peak_rss_growth_mib(lambda: dense_ba(**pb, options=opts)):.1f}")
        return

    rows = []
    for name, make in CASES.items():
        if name == "global" and args.no_global:
            continue
        reps = args.reps if name == "frontend" else max(1, args.reps // 2)
        pb = make()
        size = f"P={pb['poses'].shape[0]}, E={len(pb['ii'])}, {H}x{W}, fp32"
        ms = best_ms(lambda: projective.projective_transform(pb["poses"], pb["disps"],
                                                           pb["intrinsics"], pb["ii"], pb["jj"],
                                                           jacobian=True), reps)
        rows.append((f"{name}: projective_transform(jacobian=True)", ms, size, ""))
        ms = best_ms(lambda: dense_ba(**pb, options=opts), reps)
        rows.append((f"{name}: dense_ba(iters=2)", ms, size,
                     f"{_rss_growth(pb, args.threads):.0f} MiB"))
        ms = best_ms(lambda: dense_ba(**pb, options=replace(opts, motion_only=True)), reps)
        rows.append((f"{name}: dense_ba(iters=2, motion_only)", ms, size, ""))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    print("| op | ms per call | problem size | peak RSS growth |")
    print("|---|---:|---|---:|")
    for op, ms, size, mem in rows:
        print(f"| {op} | {ms:.1f} | {size} | {mem} |")


if __name__ == "__main__":
    main()
