"""Per-update cost of the DROID / LGU network on the CPU, split by stage; prints a markdown table.

    python benchmarks/network_speed.py [--sizes 240x320 384x512] [--edges 2] [--reps 1] [--threads 1]

Random weights and features (the cost does not depend on the values); every stage runs as the
network runs it, with the compiled ops of ``csrc/`` where they are built.  Stages:

* ``volume + pyramid``: all-pairs correlation and its 4-level pooling (once per new edge);
* ``Gaussian mask`` (LGU): ``GA`` parameters and the mask on the level-0 volume (once per new edge);
* ``offsets`` (LGU): the ``ofsMap`` / ``ofs_residual`` decoders (once per new edge);
* ``lookup``: DROID's windowed lookup, or LGU's soft mask plus deformable lookup (every update);
* ``update convs``: the update operator (encoders, GRU, heads, GraphAgg; every update).

Peak memory is the high-water mark of CPU allocations inside the stage (torch profiler allocation
events), i.e. the stage's own working memory, not counting its inputs.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
from torch._C._profiler import _EventType
from torch.profiler import ProfilerActivity, profile

from timing import best_ms  # noqa: E402  (benchmarks/ is on sys.path when run as a script)

from lgu_recon.model.deformable import level_offsets
from lgu_recon.model.network import CorrState, build_network
from lgu_recon.config.model import NetworkOptions
from lgu_recon.ops import correlation_ext
from lgu_recon.ops import correlation as C


def peak_mb(fn: Callable[[], object]) -> float:
    """High-water mark (MiB) of the allocations made while ``fn`` runs."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    sizes = []

    def walk(node):
        if node.tag == _EventType.Allocation:
            sizes.append((node.start_time_ns, node.extra_fields.alloc_size))
        for child in node.children:
            walk(child)

    for root in prof.profiler.kineto_results.experimental_event_tree():
        walk(root)
    cur = peak = 0
    for _, size in sorted(sizes):
        cur += size
        peak = max(peak, cur)
    return peak / 2 ** 20


def timed(fn: Callable[[], object], reps: int) -> tuple[float, float]:
    """(best wall ms over ``reps`` runs, peak MiB); the memory run doubles as the warm-up."""
    mem = peak_mb(fn)
    return best_ms(fn, reps, warmup=0), mem


def bench(variant: str, H: int, W: int, edges: int, reps: int) -> list[tuple[str, str, float, float]]:
    torch.manual_seed(0)
    net = build_network(NetworkOptions(variant=variant)).eval()
    o = net.options.lgu
    h, w = H // 8, W // 8
    f1, f2 = torch.randn(edges, 128, h, w), torch.randn(edges, 128, h, w)
    hid, inp = torch.rand(edges, 128, h, w) * 2 - 1, torch.rand(edges, 128, h, w)
    motion = torch.randn(edges, 4, h, w)
    coords = torch.rand(edges, h, w, 2) * torch.tensor([w - 1.0, h - 1.0])
    ii = torch.arange(edges)
    rows = []
    with torch.no_grad():
        volume = C.all_pairs_volume(f1, f2)
        rows.append(("volume + pyramid", "per new edge",
                     *timed(lambda: C.volume_pyramid(C.all_pairs_volume(f1, f2)), reps)))
        if variant == "lgu":
            pair = torch.cat([f1, f2], dim=1)

            def mask():
                p = net.GA(pair.permute(0, 2, 3, 1))
                return correlation_ext.gaussian_mask(volume, p.mean, p.cov, radius=o.gaussian_radius,
                                          strength=o.gaussian_strength, two_pi=o.two_pi)

            rows.append(("Gaussian mask", "per new edge", *timed(mask, reps)))
            rows.append(("offsets", "per new edge",
                         *timed(lambda: level_offsets(net.ofsMap, net.ofs_residual, pair, o.offset_scale), reps)))
            state = net.correlation(f1, f2)
            rows.append(("soft mask + deformable lookup", "per update",
                         *timed(lambda: net.lookup(state, coords), reps)))
        else:
            state = CorrState(C.volume_pyramid(volume))
            rows.append(("lookup", "per update", *timed(lambda: net.lookup(state, coords), reps)))
        alt = net.correlation(f1, f2, on_the_fly=True)
        rows.append(("lookup on the fly (alternative)", "per update",
                     *timed(lambda: net.lookup(alt, coords), reps)))
        corr, _ = net.lookup(state, coords)
        rows.append(("update convs", "per update",
                     *timed(lambda: net.update(hid, inp, corr, motion, ii), reps)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["240x320", "384x512"], help="HxW working sizes")
    ap.add_argument("--edges", type=int, default=2, help="edges per update")
    ap.add_argument("--reps", type=int, default=1, help="timed runs per stage (best is kept)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (1: stable numbers on a shared machine)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"CPU, {torch.get_num_threads()} threads, torch {torch.__version__}, {args.edges} edges, "
          f"fp32, best of {args.reps}\n")
    print("| size | net | stage | when | ms | ms / edge | peak MiB |")
    print("|---|---|---|---|---:|---:|---:|")
    for size in args.sizes:
        H, W = (int(v) for v in size.split("x"))
        for variant in ("droid", "lgu"):
            rows = bench(variant, H, W, args.edges, args.reps)
            for stage, when, ms, mem in rows:
                print(f"| {H}x{W} | {variant} | {stage} | {when} | {ms:.1f} | {ms / args.edges:.1f} | {mem:.1f} |")
            steady = sum(ms for stage, when, ms, _ in rows if when == "per update" and "alternative" not in stage)
            print(f"| {H}x{W} | {variant} | **total per update** | per update | {steady:.1f} | "
                  f"{steady / args.edges:.1f} | |")


if __name__ == "__main__":
    main()
