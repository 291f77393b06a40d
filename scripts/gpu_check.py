"""One prepared GPU check of the CUDA ops (``python scripts/gpu_check.py``), for a GPU box.

1. builds the CUDA extension (``csrc/cuda``) with ``torch.utils.cpp_extension`` (needs a CUDA
   torch and nvcc; ``TORCH_CUDA_ARCH_LIST`` defaults to the visible device's arch);
2. runs every parity case of ``tests/test_ops_parity.py`` on the GPU: the CUDA op against the
   torch reference on the same CUDA tensors, outputs poisoned with NaN, relative error < 1e-5
   in float32 (gradients of the correlation ops and the Gaussian mask included);
3. times each op against its reference (best of ``--reps``, synchronised);
4. times the whole frontend (tracking) at 384x512 on a rendered sequence, with the compiled ops
   and without (``LGU_RECON_EXT=0`` in a child process), and reports frames/s and the peak GPU
   memory.  ``--weights FILE`` uses a real checkpoint; without it the network is randomly
   initialised and every frame is made a keyframe (a worst-case timing, not a real run);
5. runs the DROID and LGU networks (the same weights) on three rendered frames at 384x512 under
   fp16 autocast and in fp32, and reports how far the flow targets and confidences of the
   autocast run are from the fp32 run's (:func:`autocast_error`).  A figure to note: nothing in
   lgu-recon runs the network in fp16 by default.

Prints markdown tables; exits 0 when everything passed, 1 on a parity failure or a build error,
2 when no GPU is visible (it cannot run on a CPU-only machine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import torch  # noqa: E402
from timing import best_ms  # noqa: E402


def fail(msg: str, code: int) -> None:
    print(f"gpu_check: {msg}", file=sys.stderr)
    sys.exit(code)


def require_gpu() -> torch.device:
    if torch.version.cuda is None:
        fail(f"torch {torch.__version__} has no CUDA: this check needs a CUDA torch and a GPU", 2)
    if not torch.cuda.is_available():
        fail(f"no CUDA device visible (torch {torch.__version__}, CUDA {torch.version.cuda}): "
             "this check needs a GPU", 2)
    return torch.device("cuda", torch.cuda.current_device())


def parity(dev) -> list[tuple[str, float, bool]]:
    """Every case of the CPU parity tests, on the GPU: (case, worst relative error, passed)."""
    import test_ops_parity as T

    from lgu_recon.geometry import projective, se3
    from lgu_recon.ops import ba_ext, correlation_ext, depth_filter_ext, projective_ext
    from lgu_recon.ops import correlation as C
    from lgu_recon.ops import depth_filter as F

    out = []

    def record(name, errs, tol):
        worst = max(errs) if errs else 0.0
        out.append((name, worst, worst < tol))

    for dt in (torch.float32, torch.float64):
        tol = T.TOL[dt]
        poses, disps, intr, g = T.random_scene(7, 24, 32, dt, seed=1)
        ii = torch.randint(0, 7, (30,), generator=g)
        jj = (ii + torch.randint(1, 7, (30,), generator=g)) % 7
        poses, disps, intr, ii, jj = (t.to(dev) for t in (poses, disps, intr, ii, jj))
        ref = projective.induced_flow(poses, disps, intr, ii, jj, beta=0.7)
        with T.poisoned():
            got = projective_ext.induced_flow(poses, disps, intr, ii, jj, beta=0.7)
        ok = ref < 1000
        record(f"induced_flow {dt}", [T.rel_err(got[ok], ref[ok]),
                                      0.0 if bool((got[~ok] == 1000).all()) else 1.0], tol)

        for offsets in (F.SYMMETRIC_OFFSETS, F.DROID_OFFSETS):
            K, H, W = 9, 20, 28
            gg = torch.Generator().manual_seed(2)
            c2w = se3.identity((K,), dtype=torch.float64)
            c2w[:, 0] = 0.03 * torch.arange(K, dtype=torch.float64)
            d = 0.5 * (1 + 0.02 * torch.randn(K, H, W, generator=gg, dtype=torch.float64))
            it = torch.tensor([25.0, 25.0, (W - 1) / 2, (H - 1) / 2], dtype=torch.float64)
            w2c, d, it = (t.to(dev, dt) for t in (se3.inv(c2w), d, it))
            ref = F.depth_filter(w2c, d, it, offsets, thresh=0.02)
            with T.poisoned():
                got = depth_filter_ext.depth_filter(w2c, d, it, offsets, thresh=0.02)
            differ = int((got != ref).sum())
            out.append((f"depth_filter {offsets} {dt} (pixels differing)", float(differ),
                        differ <= max(1, ref.numel() // 10_000)))

        errs = []
        for border in ("corner", "top_left"):
            for with_off in (False, True):
                for level in (0, 1):
                    vol, coords, off = T.corr_inputs(dt, 3 + level, with_off, radius=2)
                    coords = coords * 2 ** level
                    gout = torch.randn(*coords.shape[:3], 25, dtype=dt)
                    vol, coords, gout = vol.to(dev), coords.to(dev), gout.to(dev)
                    off = off.to(dev) if off is not None else None

                    def run(fn):
                        v = vol.clone().requires_grad_()
                        c = coords.clone().requires_grad_()
                        o = off.clone().requires_grad_() if off is not None else None
                        r = fn(v, c, o)
                        r.backward(gout)
                        return [r.detach(), v.grad, c.grad] + ([o.grad] if o is not None else [])

                    a = run(lambda v, c, o: C.sample_volume(v, C.sample_points(c, 2, level, o), border))
                    with T.poisoned():
                        b = run(lambda v, c, o: correlation_ext.sample_window(v, c, 2, level, o, border))
                    errs += [T.rel_err(x, y) for x, y in zip(b, a)]
        record(f"corr_lookup fwd+bwd {dt}", errs, tol)

        errs = []
        for border in ("corner", "top_left"):
            for with_off in (False, True):
                for level in (0, 1):
                    f1, f2, coords, off = T.feature_inputs(dt, 11 + level, with_off, level)
                    gout = torch.randn(*coords.shape[:3], 25, dtype=dt)
                    f1, f2, coords, gout = (t.to(dev) for t in (f1, f2, coords, gout))
                    off = off.to(dev) if off is not None else None

                    def run(fn):
                        a, b = f1.clone().requires_grad_(), f2.clone().requires_grad_()
                        c = coords.clone().requires_grad_()
                        o = off.clone().requires_grad_() if off is not None else None
                        r = fn(a, b, c, o)
                        r.backward(gout)
                        return [r.detach(), a.grad, b.grad, c.grad] + ([o.grad] if o is not None else [])

                    x = run(lambda a, b, c, o: C.sample_features(a, b, C.sample_points(c, 2, level, o), border))
                    with T.poisoned():
                        y = run(lambda a, b, c, o: correlation_ext.sample_features_window(a, b, c, 2, level, o, border))
                    errs += [T.rel_err(u, v) for u, v in zip(y, x)]
        record(f"corr_features fwd+bwd {dt}", errs, tol)

        errs = []
        for radius in (2, 4):
            vol, mean, cov = (t.to(dev) for t in T.mask_inputs(dt, 15))
            gout = torch.randn(vol.shape, dtype=dt, device=dev)

            def run(fn):
                v, m, c = (t.clone().requires_grad_() for t in (vol, mean, cov))
                r = fn(v, m, c, radius=radius)
                r.backward(gout)
                return [r.detach(), v.grad, m.grad, c.grad]

            x = run(C.gaussian_mask)
            with T.poisoned():
                y = run(correlation_ext.gaussian_mask)
            errs += [T.rel_err(u, v) for u, v in zip(y, x)]
        record(f"gaussian_mask fwd+bwd {dt}", errs, tol)

        errs = []
        for huber in (None, 1.0, 0.0):
            for depth in (True, False):
                args = [t.to(dev) for t in T.ba_inputs(dt, seed=6, per_edge_intr=huber == 1.0)]
                ref = T.reference_linearize(args, huber, depth)
                with T.poisoned():
                    got = ba_ext.ba_linearize(*args, huber=huber, depth=depth)
                pairs = [(got[1], ref.Hjj), (got[2], ref.gj)]
                if depth:
                    pairs += [(got[3], ref.Eij), (got[4], ref.Cz), (got[5], ref.bz)]
                errs += [T.rel_err(x, y) for x, y in pairs]
        record(f"ba_linearize {dt}", errs, tol)
    return out


def op_timings(dev, reps: int) -> list[tuple[str, float, float]]:
    from ba_speed import make_problem
    from ops_speed import features_fwd_bwd, mask_fwd_bwd, volume_fwd_bwd

    from lgu_recon.geometry import projective
    from lgu_recon.ops import ba, build, correlation_ext, depth_filter_ext, projective_ext
    from lgu_recon.ops import correlation as C
    from lgu_recon.ops import depth_filter as F

    Hh, Ww = 48, 64
    pb = make_problem(P=20, n_edges=90, near=3, n_long=6, h=Hh, w=Ww)
    pb = {k: (v.to(dev) if torch.is_tensor(v) else v) for k, v in pb.items()}
    poses, disps, intr = pb["poses"], pb["disps"], pb["intrinsics"]
    rows = []

    def pair(name, ref_fn, ext_fn):
        with build.reference_only():
            t_ref = best_ms(ref_fn, reps, sync=torch.cuda.synchronize)
        rows.append((name, t_ref, best_ms(ext_fn, reps, sync=torch.cuda.synchronize)))

    ii, jj = torch.meshgrid(torch.arange(20, device=dev), torch.arange(20, device=dev), indexing="ij")
    keep = ii != jj
    ii, jj = ii[keep], jj[keep]
    pair("induced_flow (380 edges, 48x64)",
         lambda: projective.induced_flow(poses, disps, intr, ii, jj),
         lambda: projective_ext.induced_flow(poses, disps, intr, ii, jj))
    pair("depth_filter (20 kf, 48x64)",
         lambda: F.depth_filter(poses, disps, intr),
         lambda: depth_filter_ext.depth_filter(poses, disps, intr))
    N = 16
    f1 = torch.randn(N, 128, Hh, Ww, device=dev)
    f2 = torch.randn(N, 128, Hh, Ww, device=dev)
    pyr = C.volume_pyramid(C.all_pairs_volume(f1, f2))
    coords = projective.coords_grid(Hh, Ww, device=dev)[None].repeat(N, 1, 1, 1) + 2 * torch.randn(
        N, Hh, Ww, 2, device=dev)
    pair(f"corr_lookup fwd ({N} edges, 4 levels, r=3)",
         lambda: C.lookup(pyr, coords, 3), lambda: correlation_ext.lookup(pyr, coords, 3))
    offs = [torch.randn(N, Hh, Ww, 7, 7, 2, device=dev) for _ in range(4)]

    pair(f"corr_lookup deformable fwd+bwd ({N} edges)", volume_fwd_bwd(C.lookup, pyr, coords, offs),
         volume_fwd_bwd(correlation_ext.lookup, pyr, coords, offs))
    mean = coords + torch.randn(coords.shape, device=dev)
    cov = 0.05 + 5 * torch.rand(coords.shape, device=dev)

    pair(f"gaussian_mask fwd+bwd ({N} edges, r=4)",
         mask_fwd_bwd(C.gaussian_mask, pyr[0], mean, cov), mask_fwd_bwd(correlation_ext.gaussian_mask, pyr[0], mean, cov))
    del pyr
    fpyr = C.feature_pyramid(f2)
    pair(f"corr_features fwd ({N} edges, 4 levels, r=3)",
         lambda: C.lookup_on_the_fly(f1, fpyr, coords, 3),
         lambda: correlation_ext.lookup_on_the_fly(f1, fpyr, coords, 3))

    pair(f"corr_features deformable fwd+bwd ({N} edges)",
         features_fwd_bwd(C.lookup_on_the_fly, f1, fpyr, coords, offs),
         features_fwd_bwd(correlation_ext.lookup_on_the_fly, f1, fpyr, coords, offs))
    pair("dense_ba(iters=2) (20 kf, 90 edges, 48x64)", lambda: ba.dense_ba(**pb),
         lambda: ba.dense_ba(**pb))
    return rows


FRONTEND_CHILD = r"""
import json, sys, time, torch
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from lgu_recon import synthetic
from lgu_recon.config import load_config
from lgu_recon.io.frames import Frame, sequence_from_frames
from lgu_recon.slam.system import Slam
from lgu_recon.matchers.network import NetworkMatcher, load_network_matcher
from lgu_recon.model.network import build_network
from lgu_recon.config.model import NetworkOptions
n, weights = int(sys.argv[2]), sys.argv[3]
syn = synthetic.render_sequence(n_frames=n, size=(384, 512))
frames = [Frame(i, float(t), syn.images[i], None) for i, t in enumerate(syn.timestamps)]
seq = sequence_from_frames(frames, name="synthetic", source=Path("synthetic"),
                           intrinsics=syn.intrinsics, calibration=None, original_size=(384, 512))
over = {"device": "cuda", "backend": {"enabled": False}}
if not weights:  # random features: make every frame a keyframe (the frontend's worst case)
    over["tracking"] = {"filter_thresh": -1.0, "min_confidence": 0.0}  # and none is checked
cfg = load_config(None, None, over)
if weights:
    matcher = load_network_matcher("lgu", weights, device="cuda")
else:
    matcher = NetworkMatcher(build_network(NetworkOptions(variant="lgu")), device="cuda")
torch.cuda.reset_peak_memory_stats()
res = Slam(cfg, matcher, device="cuda").run(seq)[0]
t = res.timings["tracking"]
print(json.dumps({"frames": n, "tracking_s": t, "fps": n / t,
                  "keyframes": int(len(res.keyframes)),
                  "peak_gpu_mib": torch.cuda.max_memory_allocated() / 2**20}))
"""


def frontend(n_frames: int, weights: str | None) -> list[tuple[str, dict]]:
    rows = []
    for label, env in (("compiled ops", {}), ("torch reference (LGU_RECON_EXT=0)", {"LGU_RECON_EXT": "0"})):
        proc = subprocess.run([sys.executable, "-c", FRONTEND_CHILD, str(ROOT), str(n_frames), weights or ""],
                              capture_output=True, text=True, env={**os.environ, **env}, timeout=900)
        if proc.returncode != 0:
            rows.append((label, {"error": (proc.stderr.strip().splitlines() or ["?"])[-1]}))
            continue
        rows.append((label, json.loads(proc.stdout.strip().splitlines()[-1])))
    return rows


def autocast_error(dev, variant: str, weights: str | None, dtype: torch.dtype = torch.float16,
                   size: tuple[int, int] = (384, 512), iters: int = 3) -> dict:
    """The ``variant`` network's correspondences under ``torch.autocast(dtype)`` against float32
    on ``dev``: the largest and mean absolute difference of the flow targets (grid px) and of the
    confidences after ``iters`` updates of the edges between three rendered frames (identity
    poses, constant depth: the network's own refinement from a poor start, as at a new edge).
    Random weights (seed 0) without ``weights``."""
    from lgu_recon import synthetic
    from lgu_recon.config.model import NetworkOptions
    from lgu_recon.matchers.network import NetworkMatcher, load_network_matcher
    from lgu_recon.model.network import build_network
    from lgu_recon.slam.buffer import KeyframeBuffer

    syn = synthetic.render_sequence(n_frames=3, size=size)
    images = torch.from_numpy(syn.images).permute(0, 3, 1, 2).contiguous()
    ii, jj = torch.tensor([0, 1, 1, 2]), torch.tensor([1, 0, 2, 1])
    out = {}
    for mode in ("float32", str(dtype).replace("torch.", "")):
        torch.manual_seed(0)
        matcher = (load_network_matcher(variant, weights, device=dev) if weights else
                   NetworkMatcher(build_network(NetworkOptions(variant=variant)), device=dev))
        buf = KeyframeBuffer(3, size, torch.as_tensor(syn.intrinsics, dtype=torch.float32), matcher.grid,
                             device=dev)
        with torch.no_grad(), torch.autocast(torch.device(dev).type, dtype=dtype, enabled=mode != "float32"):
            for k in range(3):
                buf.append(k, float(k), matcher.features(images[k].to(dev)))
                buf.disps[k] = 0.5
            for _ in range(iters):
                c = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
        out[mode] = (c.targets.float(), c.weights.float())
    (t32, w32), (t16, w16) = out.values()
    dt, dw = (t16 - t32).abs(), (w16 - w32).abs()
    return {"target_max_px": float(dt.max()), "target_mean_px": float(dt.mean()),
            "weight_max": float(dw.max()), "weight_mean": float(dw.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--frames", type=int, default=60, help="frames of the frontend run")
    ap.add_argument("--weights", help="LGU checkpoint for the frontend run (default: random init)")
    ap.add_argument("--skip-frontend", action="store_true")
    args = ap.parse_args(argv)
    dev = require_gpu()
    os.environ.setdefault("LGU_RECON_CUDA", "1")
    os.environ.setdefault("CUDA_HOME", "/usr/local/cuda")
    if "TORCH_CUDA_ARCH_LIST" not in os.environ:
        major, minor = torch.cuda.get_device_capability(dev)
        os.environ["TORCH_CUDA_ARCH_LIST"] = f"{major}.{minor}"
    from lgu_recon.ops import build

    print(f"gpu_check: {torch.cuda.get_device_name(dev)}, torch {torch.__version__}, "
          f"CUDA {torch.version.cuda}")
    t = time.perf_counter()
    try:
        build.module("cuda")
        build.module("cpu")
    except build.ExtensionUnavailable as e:
        fail(f"the CUDA ops did not build: {e}", 1)
    print(f"extensions ready in {time.perf_counter() - t:.1f} s\n")

    results = parity(dev)
    print("| parity case (GPU) | worst rel. error | ok |\n|---|---:|---|")
    for name, err, ok in results:
        print(f"| {name} | {err:.2e} | {'yes' if ok else 'NO'} |")
    all_ok = all(ok for _, _, ok in results)

    print("\n| op (GPU) | torch reference (ms) | CUDA (ms) | speed-up |\n|---|---:|---:|---:|")
    for name, t_ref, t_ext in op_timings(dev, args.reps):
        print(f"| {name} | {t_ref:.2f} | {t_ext:.2f} | {t_ref / t_ext:.1f}x |")

    if not args.skip_frontend:
        print(f"\n| frontend 384x512, {args.frames} frames | frames/s | tracking (s) | keyframes "
              "| peak GPU MiB |\n|---|---:|---:|---:|---:|")
        for label, r in frontend(args.frames, args.weights):
            if "error" in r:
                print(f"| {label} | failed: {r['error']} | | | |")
            else:
                print(f"| {label} | {r['fps']:.1f} | {r['tracking_s']:.2f} | {r['keyframes']} "
                      f"| {r['peak_gpu_mib']:.0f} |")
    print("\n| network, fp16 autocast against fp32 (384x512, 3 updates) | target max (grid px) "
          "| target mean | confidence max | confidence mean |\n|---|---:|---:|---:|---:|")
    for variant in ("droid", "lgu"):
        weights = args.weights if variant == "lgu" else None
        e = autocast_error(dev, variant, weights)
        print(f"| {variant} ({'weights ' + weights if weights else 'random weights'}) "
              f"| {e['target_max_px']:.2e} | {e['target_mean_px']:.2e} | {e['weight_max']:.2e} "
              f"| {e['weight_mean']:.2e} |")
    print(f"\ngpu_check: {'PASSED' if all_ok else 'PARITY FAILED'}")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
