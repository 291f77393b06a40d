"""Speed of the compiled (C++ CPU) ops against their torch references
(``python benchmarks/ops_speed.py``).

Prints a markdown table, best of ``--reps`` wall-clock times after one warm-up call, on the
problem sizes of the SLAM frontend (1/8 grid of 384x512 = 48x64):

* ``induced_flow``: all 380 directed pairs of 20 keyframes (the motion filter and the graph's
  proximity edges);
* ``depth_filter``: 20 keyframes, the symmetric +-3 neighbours;
* ``corr_lookup``: the 4-level radius-3 window lookup of 8 edges (plain, and deformable with
  the backward to the volume and offsets);
* ``gaussian_mask``: LGU's mask (radius 4) on the level-0 volume of those 8 edges, forward and
  backward to the volume, means and variances;
* ``corr_features``: the same lookups from features (on-the-fly correlation, as in global BA),
  plain forward, and deformable forward and backward to both feature maps and the offsets;
* ``ba_linearize``: ``ops.ba._linearize`` of a 20-keyframe window, 90 edges;
* ``dense_ba``: a whole ``dense_ba(iters=2)`` call on that window, the torch reference against
  the compiled system (``ba_schur``: linearisation, depth blocks and Schur complement in one
  pass over each depth frame's pixels) and depth back-substitution; the damped Cholesky solve
  of the pose system is torch's in both rows.  The issue's bar is >= 3x here.

The first run builds the extension (about 35 s); timings on a shared machine are only meaningful
when nothing else runs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ba_speed import make_problem  # noqa: E402
from timing import best_ms  # noqa: E402

from lgu_recon.geometry import projective  # noqa: E402
from lgu_recon.ops import ba, ba_ext, build, correlation_ext, depth_filter_ext, projective_ext  # noqa: E402
from lgu_recon.ops import correlation as C  # noqa: E402
from lgu_recon.ops import depth_filter as F  # noqa: E402

H, W = 48, 64


def compiled_linearize(poses, disps, intrinsics, targets, weights, ii, jj, options, depth, ws):
    """``ba._linearize`` through the extension (what the BA's dispatch calls)."""
    return ba._Linearization(*ba_ext.ba_linearize(poses, disps, intrinsics, targets, weights, ii,
                                                jj, options.huber, depth))


def volume_fwd_bwd(lookup, pyr, coords, offsets):
    """A run of a deformable volume lookup (radius 3) and its backward to the volumes and
    offsets (the case shared with scripts/gpu_check.py)."""
    def run():
        vols = [v.detach().requires_grad_() for v in pyr]
        o = [t.detach().requires_grad_() for t in offsets]
        lookup(vols, coords, 3, o).sum().backward()
    return run


def mask_fwd_bwd(mask, volume, mean, cov):
    """A run of a Gaussian mask (radius 4) and its backward to the volume and parameters."""
    def run():
        v, m, c = (t.detach().requires_grad_() for t in (volume, mean, cov))
        mask(v, m, c, radius=4).sum().backward()
    return run


def features_fwd_bwd(lookup, fmap1, pyramid, coords, offsets):
    """A run of a deformable on-the-fly lookup (radius 3) and its backward to both feature maps
    and the offsets."""
    def run():
        a = fmap1.detach().requires_grad_()
        levels = [t.detach().requires_grad_() for t in pyramid]
        o = [t.detach().requires_grad_() for t in offsets]
        lookup(a, levels, coords, 3, o).sum().backward()
    return run


def rows(reps: int):
    g = torch.Generator().manual_seed(0)
    pb = make_problem(P=20, n_edges=90, near=3, n_long=6, h=H, w=W)
    poses, disps, intr = pb["poses"], pb["disps"], pb["intrinsics"]
    out = []

    def pair(name, size, ref_fn, ext_fn):
        with build.reference_only():
            t_ref = best_ms(ref_fn, reps)
        t_ext = best_ms(ext_fn, reps)
        out.append((name, size, t_ref, t_ext))

    # frame distance over all pairs
    ii, jj = torch.meshgrid(torch.arange(20), torch.arange(20), indexing="ij")
    keep = ii != jj
    ii, jj = ii[keep], jj[keep]
    pair("induced_flow", f"380 edges, {H}x{W}",
         lambda: projective.induced_flow(poses, disps, intr, ii, jj, beta=0.5),
         lambda: projective_ext.induced_flow(poses, disps, intr, ii, jj, beta=0.5))

    # depth filter
    pair("depth_filter", f"20 keyframes x 6 neighbours, {H}x{W}",
         lambda: F.depth_filter(poses, disps, intr, F.SYMMETRIC_OFFSETS, 0.02),
         lambda: depth_filter_ext.depth_filter(poses, disps, intr, F.SYMMETRIC_OFFSETS, 0.02))

    # correlation lookup: 8 edges, 4 levels, radius 3
    N = 8
    f1 = torch.randn(N, 128, H, W, generator=g)
    f2 = torch.randn(N, 128, H, W, generator=g)
    pyr = C.volume_pyramid(C.all_pairs_volume(f1, f2))
    coords = projective.coords_grid(H, W)[None].repeat(N, 1, 1, 1)
    coords = coords + 2 * torch.randn(coords.shape, generator=g)
    pair("corr_lookup (forward)", f"{N} edges, 4 levels, r=3, {H}x{W}",
         lambda: C.lookup(pyr, coords, 3),
         lambda: correlation_ext.lookup(pyr, coords, 3))
    offs = [torch.randn(N, H, W, 7, 7, 2, generator=g) for _ in range(4)]

    pair("corr_lookup (deformable, fwd+bwd)", f"{N} edges, 4 levels, r=3, {H}x{W}",
         volume_fwd_bwd(C.lookup, pyr, coords, offs),
         volume_fwd_bwd(correlation_ext.lookup, pyr, coords, offs))

    # LGU's Gaussian mask on the level-0 volume, forward and backward (to volume and parameters)
    mean = coords + torch.randn(coords.shape, generator=g)
    cov = 0.05 + 5 * torch.rand(coords.shape, generator=g)

    pair("gaussian_mask (fwd+bwd)", f"{N} edges, r=4, {H}x{W}",
         mask_fwd_bwd(C.gaussian_mask, pyr[0], mean, cov),
         mask_fwd_bwd(correlation_ext.gaussian_mask, pyr[0], mean, cov))
    del pyr

    # on-the-fly correlation from features (global BA's path)
    fpyr = C.feature_pyramid(f2)
    pair("corr_features (on-the-fly, forward)", f"{N} edges, 4 levels, r=3, {H}x{W}",
         lambda: C.lookup_on_the_fly(f1, fpyr, coords, 3),
         lambda: correlation_ext.lookup_on_the_fly(f1, fpyr, coords, 3))

    pair("corr_features (deformable, fwd+bwd)", f"{N} edges, 4 levels, r=3, {H}x{W}",
         features_fwd_bwd(C.lookup_on_the_fly, f1, fpyr, coords, offs),
         features_fwd_bwd(correlation_ext.lookup_on_the_fly, f1, fpyr, coords, offs))

    # BA: the linearisation alone, in the planar layout dense_ba hands it
    E = len(pb["ii"])
    tg = pb["targets"].reshape(E, H * W, 2).transpose(1, 2).contiguous()
    wt = pb["weights"].reshape(E, H * W, 2).transpose(1, 2).contiguous()
    k = intr.reshape(1, 4)
    opts = ba.BAOptions()
    ws = ba._Workspace(disps.dtype, disps.device)
    pair("ba_linearize", f"20 keyframes, {E} edges, {H}x{W}",
         lambda: ba._linearize(poses, disps, k, tg, wt, pb["ii"], pb["jj"], opts, True, ws),
         lambda: compiled_linearize(poses, disps, k, tg, wt, pb["ii"], pb["jj"], opts, True, ws))

    # the whole BA call: the reference everywhere, against the compiled linearisation,
    # Schur complement and back-substitution (the pose solve is torch's in both)
    pair("dense_ba(iters=2)", f"20 keyframes, {E} edges, {H}x{W}",
         lambda: ba.dense_ba(**pb, options=opts), lambda: ba.dense_ba(**pb, options=opts))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, help="torch (and extension) threads; default torch's")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    t = time.perf_counter()
    try:
        build.module("cpu")
    except build.ExtensionUnavailable as e:
        print(f"the C++ ops are not available: {e}", file=sys.stderr)
        return 1
    ready = time.perf_counter() - t
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; extension ready in "
          f"{ready:.1f} s\n")
    print("| op | size | torch reference (ms) | C++ (ms) | speed-up |")
    print("|---|---|---:|---:|---:|")
    for name, size, t_ref, t_ext in rows(args.reps):
        print(f"| {name} | {size} | {t_ref:.1f} | {t_ext:.1f} | {t_ref / t_ext:.1f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
