"""The compiled (C++ CPU) ops against their torch references on fresh random inputs.

Each op runs with its outputs poisoned: under ``torch.use_deterministic_algorithms(True)`` every
tensor the extension allocates with ``at::empty`` starts filled with NaN, so an element the
kernel forgets to write fails the comparison.  The error measure (:func:`rel_err`) is
element-wise: each difference relative to its own reference element (floored at 1 % of the
tensor's largest), under 1e-5 in float32 (1e-10 in float64), with the non-finite elements
required at the same places.  Skips, with the reason, where the extension cannot be built here.

The first test in a process builds the extension (about 35 s on 2 cores; later processes load
it from the cache in ``~/.cache/lgu_recon`` in well under a second).
"""

from __future__ import annotations

import contextlib
import math
import shutil
import time

import pytest
import torch

from lgu_recon.geometry import projective, se3
from lgu_recon.config.options import SensorOptions
from lgu_recon.ops import ba, ba_ext, build, correlation_ext, depth_filter_ext, point_to_plane
from lgu_recon.ops import lattice, lattice_ext, point_to_plane_ext, projective_ext
from lgu_recon.ops import correlation as C
from lgu_recon.ops import depth_filter as F

from helpers.planes import plane_inverse_depth

TOL = {torch.float32: 1e-5, torch.float64: 1e-10}
FLOOR = 1e-2  # see rel_err
# Gauss-Newton sums (H, g, E, C, b, S) add thousands of mixed-sign terms; float32 rounding is
# relative to the terms, which are of the tensor's own scale, not to a small cancelled sum
SUM_FLOOR = 0.1


ROUNDING_FACTOR = 3.0
EPS32 = float(torch.finfo(torch.float32).eps)


def as_float64(kwargs: dict) -> dict:
    """``kwargs`` with its floating-point tensors in float64 (the same values): the inputs of the
    reference's float64 run that :func:`assert_as_accurate` measures against."""
    return {k: v.double() if torch.is_tensor(v) and v.is_floating_point() else v for k, v in kwargs.items()}


def assert_as_accurate(name: str, out: torch.Tensor, ref: torch.Tensor, exact: torch.Tensor,
                       floor: float = FLOOR) -> None:
    """The compiled float32 result ``out`` is as accurate as the torch reference's float32 ``ref``:
    its :func:`rel_err` against ``exact`` (the reference run in float64 on the same input values)
    within :data:`ROUNDING_FACTOR` of the reference's own plus 4 float32 epsilons.

    Float32 parity is held to this instead of a fixed figure because the rounding itself is the
    machine's: the extension is built with ``-march=native``, whose vector width sets the order of
    its sums (a fixed bound measured on one CPU failed on another by 1.5-2.5x), and torch's own
    kernels differ by CPU too.  Measured on an AMD EPYC: the compiled error over the reference's
    at most 0.93 for the linearisations' pieces and 1.6 for the BA's solved poses and depths
    (where the solve amplifies rounding); a defect is far beyond either (errors of 1e-3 and more)."""
    e_out = rel_err(out.double(), exact.double(), floor)
    e_ref = rel_err(ref.double(), exact.double(), floor)
    assert e_out <= ROUNDING_FACTOR * e_ref + 4 * EPS32, (name, e_out, e_ref)


@pytest.fixture(scope="module")
def ext():
    t0 = time.perf_counter()
    try:
        mod = build.module("cpu")
    except build.ExtensionUnavailable as e:
        pytest.skip(f"C++ extension not available here: {e}")
    print(f"\nC++ ops ready in {time.perf_counter() - t0:.1f} s (cache {build.cache_dir()})")
    return mod


@contextlib.contextmanager
def poisoned():
    """Fresh ``at::empty`` outputs are NaN-filled (int ones max-filled) inside this block."""
    prev = torch.are_deterministic_algorithms_enabled()
    import torch.utils.deterministic as det

    prev_fill = det.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True)
    det.fill_uninitialized_memory = True
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(prev)
        det.fill_uninitialized_memory = prev_fill


def rel_err(out: torch.Tensor, ref: torch.Tensor, floor: float = FLOOR) -> float:
    """Largest element-wise relative error ``|out - ref| / (|ref| + floor * max|ref|)``.

    Small elements are held to their own magnitude, down to ``floor`` of the tensor's largest
    (below that, float rounding of the larger terms that cancelled into them dominates).  The
    non-finite elements must sit at the same places with the same values (NaN where NaN).
    """
    assert out.shape == ref.shape and out.dtype == ref.dtype, (out.shape, ref.shape, out.dtype)
    if ref.numel() == 0:
        return 0.0
    finite = torch.isfinite(ref)
    assert torch.equal(torch.isfinite(out), finite), \
        f"non-finite at {(torch.isfinite(out) != finite).sum().item()} elements where the reference differs"
    assert torch.equal(torch.isnan(out), torch.isnan(ref)), "NaN pattern differs"
    assert torch.equal(out[~finite & ~torch.isnan(ref)], ref[~finite & ~torch.isnan(ref)]), "inf signs differ"
    o, r = out[finite].double(), ref[finite].double()
    if r.numel() == 0:
        return 0.0
    scale = r.abs().max().item()
    return ((o - r).abs() / (r.abs() + floor * scale + 1e-300)).max().item()


def test_rel_err_is_element_wise():
    ref = torch.tensor([1000.0, 1.0, math.nan, math.inf])
    assert rel_err(ref.clone(), ref) == 0.0
    small_off = ref.clone()
    small_off[1] = 1.1  # 1e-4 of the largest value, but 10 % of its own
    assert rel_err(small_off, ref) == pytest.approx(0.1 / 11.0)
    moved = torch.tensor([1000.0, math.nan, 1.0, math.inf])  # as many NaNs, elsewhere
    with pytest.raises(AssertionError, match="non-finite|NaN"):
        rel_err(moved, ref)
    with pytest.raises(AssertionError, match="inf"):
        rel_err(torch.tensor([1000.0, 1.0, math.nan, -math.inf]), ref)


def test_poisoning_fills_new_outputs_with_nan():
    with poisoned():
        assert torch.isnan(torch.empty(3)).all()


def test_reference_only_and_disable_switch(ext, monkeypatch):
    x = torch.zeros(1, 4, 4)
    assert build.use("induced_flow", x)
    with build.reference_only():
        assert not build.use("induced_flow", x)
    monkeypatch.setenv("LGU_RECON_EXT", "0")
    assert not build.use("induced_flow", x)
    assert all(v.startswith("cpu: reference") for v in build.implementations().values())
    monkeypatch.delenv("LGU_RECON_EXT")
    assert not build.use("induced_flow", x.half())  # no half kernels: reference
    imp = build.implementations(build=False)
    assert set(imp) == set(build.OPS) and all("cpu: C++ extension" in v for v in imp.values())


# -- geometry --------------------------------------------------------------------------------

def random_scene(P: int, h: int, w: int, dtype, seed: int, step: float = 0.08):
    """Poses moving forward and sideways with small rotations, inverse depths in [0.1, 1]."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    xi = torch.zeros(P, 6, dtype=f64)
    xi[:, 0] = step * torch.randn(P, generator=g, dtype=f64).cumsum(0)
    xi[:, 2] = -step * torch.arange(P, dtype=f64)
    xi[:, 3:] = 0.02 * torch.randn(P, 3, generator=g, dtype=f64)
    poses = se3.exp(xi)
    disps = 0.1 + 0.9 * torch.rand(P, h, w, generator=g, dtype=f64)
    intr = torch.tensor([0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2], dtype=f64)
    return poses.to(dtype), disps.to(dtype), intr.to(dtype), g


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_induced_flow(ext, dtype):
    poses, disps, intr, g = random_scene(7, 24, 32, dtype, seed=1)
    ii = torch.randint(0, 7, (30,), generator=g)
    jj = (ii + torch.randint(1, 7, (30,), generator=g)) % 7  # no ii == jj
    # a far jump: most points behind the camera, so the edge gets 1000
    poses[6] = se3.compose(se3.exp(torch.tensor([0, 0, 3.0, 0, 3.0, 0], dtype=dtype)), poses[6])
    ii[0], jj[0] = 0, 6
    ref = projective.induced_flow(poses, disps, intr, ii, jj, beta=0.7)
    with poisoned():
        out = projective_ext.induced_flow(poses, disps, intr, ii, jj, beta=0.7)
    ok = ref < 1000
    assert not ok[0] and ok.sum() >= 15
    assert (out[~ok] == 1000).all()
    assert rel_err(out[ok], ref[ok]) < TOL[dtype]  # not dominated by the 1000s


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("offsets", [F.SYMMETRIC_OFFSETS, F.DROID_OFFSETS])
def test_depth_filter(ext, dtype, offsets):
    """Views of one noisy wall: counts spread over 0..6; a flipped count would need a decision
    within rounding of its threshold, so at most a handful of pixels in 10^4 may differ."""
    K, H, W = 9, 20, 28
    g = torch.Generator().manual_seed(2)
    f64 = torch.float64
    c2w = se3.identity((K,), dtype=f64)
    c2w[:, 0] = 0.03 * torch.arange(K, dtype=f64)
    w2c = se3.inv(c2w)
    disps = 0.5 * (1 + 0.02 * torch.randn(K, H, W, generator=g, dtype=f64))
    disps[:, :3, :4] = 0.0  # missing depth
    intr = torch.tensor([25.0, 25.0, (W - 1) / 2, (H - 1) / 2], dtype=f64)
    w2c, disps, intr = w2c.to(dtype), disps.to(dtype), intr.to(dtype)
    ref = F.depth_filter(w2c, disps, intr, offsets, thresh=0.02)
    with poisoned():
        out = depth_filter_ext.depth_filter(w2c, disps, intr, offsets, thresh=0.02)
    assert out.dtype == ref.dtype == torch.int32 and out.shape == ref.shape
    hist = torch.bincount(ref.flatten(), minlength=7)
    assert (hist[1:6] > 0).all(), hist  # a non-trivial mix of counts
    differ = int((out != ref).sum())
    assert differ <= max(1, ref.numel() // 10_000), differ
    assert (out - ref).abs().max() <= 1


# -- correlation ------------------------------------------------------------------------------

def corr_inputs(dtype, seed, with_offsets, N=2, h=5, w=6, H=9, W=11, radius=2):
    g = torch.Generator().manual_seed(seed)
    vol = torch.randn(N, h, w, H, W, generator=g, dtype=dtype)
    # points across and beyond the borders, plus non-finite ones
    coords = torch.empty(N, h, w, 2, dtype=dtype)
    coords[..., 0] = torch.rand(N, h, w, generator=g, dtype=dtype) * (W + 6) - 3
    coords[..., 1] = torch.rand(N, h, w, generator=g, dtype=dtype) * (H + 6) - 3
    coords[0, 0, 0, 0] = math.nan
    coords[0, 0, 1, 1] = math.inf
    R = 2 * radius + 1
    off = 1.5 * torch.randn(N, h, w, R, R, 2, generator=g, dtype=dtype) if with_offsets else None
    return vol, coords, off


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("border", ["corner", "top_left"])
@pytest.mark.parametrize("with_offsets", [False, True])
@pytest.mark.parametrize("level", [0, 1])
def test_corr_lookup_forward_backward(ext, dtype, border, with_offsets, level):
    radius = 2
    vol, coords, off = corr_inputs(dtype, seed=3 + level, with_offsets=with_offsets, radius=radius)
    coords = coords * 2 ** level  # level-0 pixels that land on this level's grid
    coords[0, 0, 0, 0] = math.nan
    g = torch.Generator().manual_seed(9)
    grad_out = torch.randn(*coords.shape[:3], (2 * radius + 1) ** 2, generator=g, dtype=dtype)

    def run(fn):
        v = vol.clone().requires_grad_()
        c = coords.clone().requires_grad_()
        o = off.clone().requires_grad_() if off is not None else None
        out = fn(v, c, o)
        out.backward(grad_out)
        return [out.detach(), v.grad, c.grad] + ([o.grad] if o is not None else [])

    ref = run(lambda v, c, o: C.sample_volume(v, C.sample_points(c, radius, level, o), border))
    with poisoned():
        got = run(lambda v, c, o: correlation_ext.sample_window(v, c, radius, level, o, border))
    names = ["forward", "grad volume", "grad coords", "grad offsets"]
    for name, a, b in zip(names, got, ref):
        assert rel_err(a, b) < TOL[dtype], name
    assert ref[0].abs().sum() > 0 and ref[1].abs().sum() > 0


def test_corr_lookup_pyramid_matches_reference_lookup(ext):
    torch.manual_seed(4)
    f1, f2 = torch.randn(3, 16, 6, 8), torch.randn(3, 16, 6, 8)
    pyr = C.volume_pyramid(C.all_pairs_volume(f1, f2), levels=3)
    coords = projective.coords_grid(6, 8)[None].repeat(3, 1, 1, 1) + torch.randn(3, 6, 8, 2)
    offs = [None, torch.randn(3, 6, 8, 7, 7, 2), None]
    ref = C.lookup(pyr, coords, 3, offs)
    with poisoned():
        out = correlation_ext.lookup(pyr, coords, 3, offs)
    assert out.shape == ref.shape == (3, 3 * 49, 6, 8)
    assert rel_err(out, ref) < 1e-5


def test_corr_lookup_only_needed_grads(ext):
    vol, coords, off = corr_inputs(torch.float32, seed=5, with_offsets=True)
    v = vol.clone().requires_grad_()
    out = correlation_ext.sample_window(v, coords, 2, 0, off)  # only the volume needs a gradient
    out.sum().backward()
    ref_v = vol.clone().requires_grad_()
    C.sample_volume(ref_v, C.sample_points(coords, 2, 0, off)).sum().backward()
    assert rel_err(v.grad, ref_v.grad) < 1e-5


def feature_inputs(dtype, seed, with_offsets, level, N=2, C=12, h=5, w=6, H=9, W=11, radius=2):
    """Features of both frames (already scaled), and window coords across and beyond the
    borders of the level's grid, with a NaN and an inf."""
    _, coords, off = corr_inputs(dtype, seed, with_offsets, N, h, w, H, W, radius)
    g = torch.Generator().manual_seed(seed + 100)
    f1 = torch.randn(N, C, h, w, generator=g, dtype=dtype)
    f2 = torch.randn(N, C, H, W, generator=g, dtype=dtype)
    coords = coords * 2 ** level
    coords[0, 0, 0, 0] = math.nan
    coords[1, 2, 3, 1] = math.inf
    return f1, f2, coords, off


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("border", ["corner", "top_left"])
@pytest.mark.parametrize("with_offsets", [False, True])
@pytest.mark.parametrize("level", [0, 1])
def test_corr_features_forward_backward(ext, dtype, border, with_offsets, level):
    """On-the-fly correlation window and its gradients to both feature maps, coords, offsets."""
    radius = 2
    f1, f2, coords, off = feature_inputs(dtype, 11 + level, with_offsets, level, radius=radius)
    g = torch.Generator().manual_seed(12)
    grad_out = torch.randn(*coords.shape[:3], (2 * radius + 1) ** 2, generator=g, dtype=dtype)

    def run(fn):
        a, b = f1.clone().requires_grad_(), f2.clone().requires_grad_()
        c = coords.clone().requires_grad_()
        o = off.clone().requires_grad_() if off is not None else None
        out = fn(a, b, c, o)
        out.backward(grad_out)
        return [out.detach(), a.grad, b.grad, c.grad] + ([o.grad] if o is not None else [])

    ref = run(lambda a, b, c, o: C.sample_features(a, b, C.sample_points(c, radius, level, o), border))
    with poisoned():
        got = run(lambda a, b, c, o: correlation_ext.sample_features_window(a, b, c, radius, level, o, border))
    names = ["forward", "grad f1", "grad f2", "grad coords", "grad offsets"]
    for name, a, b in zip(names, got, ref):
        assert rel_err(a, b) < TOL[dtype], name
    assert all(r.abs().sum() > 0 for r in ref)


def test_lookup_on_the_fly_matches_reference(ext):
    torch.manual_seed(13)
    f1, f2 = torch.randn(3, 32, 6, 8), torch.randn(3, 32, 6, 8)
    pyr = C.feature_pyramid(f2, levels=3)
    coords = projective.coords_grid(6, 8)[None].repeat(3, 1, 1, 1) + 2 * torch.randn(3, 6, 8, 2)
    offs = [torch.randn(3, 6, 8, 7, 7, 2), torch.randn(3, 6, 8, 7, 7, 2), None]
    ref = C.lookup_on_the_fly(f1, pyr, coords, 3, offs)
    with poisoned():
        out = correlation_ext.lookup_on_the_fly(f1, pyr, coords, 3, offs)
    assert out.shape == ref.shape == (3, 3 * 49, 6, 8)
    assert rel_err(out, ref) < 1e-5
    # and both equal the all-pairs lookup
    vol = C.lookup(C.volume_pyramid(C.all_pairs_volume(f1, f2), levels=3), coords, 3, offs)
    assert rel_err(out, vol) < 1e-5
    var = correlation_ext.window_variance_on_the_fly(f1, pyr[1], coords, 2, 1)
    assert rel_err(var, C.window_variance_on_the_fly(f1, pyr[1], coords, 2, 1)) < 1e-5


def test_corr_features_only_needed_grads(ext):
    f1, f2, coords, off = feature_inputs(torch.float32, 14, True, 0)
    b = f2.clone().requires_grad_()
    correlation_ext.sample_features_window(f1, b, coords, 2, 0, off).sum().backward()  # only f2 needs one
    ref_b = f2.clone().requires_grad_()
    C.sample_features(f1, ref_b, C.sample_points(coords, 2, 0, off)).sum().backward()
    assert rel_err(b.grad, ref_b.grad) < 1e-5


def mask_inputs(dtype, seed, N=2, h=4, w=5, H=9, W=11):
    """A volume and Gaussian parameters: means across, beyond and far off the grid, variances
    from very narrow to wide."""
    g = torch.Generator().manual_seed(seed)
    vol = torch.randn(N, h, w, H, W, generator=g, dtype=dtype)
    mean = torch.empty(N, h, w, 2, dtype=dtype)
    mean[..., 0] = torch.rand(N, h, w, generator=g, dtype=dtype) * (W + 8) - 4
    mean[..., 1] = torch.rand(N, h, w, generator=g, dtype=dtype) * (H + 8) - 4
    mean[0, 0, 0] = 1e4  # the DROID-equivalent init: the window is off the grid
    cov = 0.05 + 5 * torch.rand(N, h, w, 2, generator=g, dtype=dtype)
    cov[0, 1, 1, 0] = 1e-3
    return vol, mean, cov


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("radius", [2, 4])
def test_gaussian_mask_forward_backward(ext, dtype, radius):
    vol, mean, cov = mask_inputs(dtype, 15)
    g = torch.Generator().manual_seed(16)
    grad_out = torch.randn(vol.shape, generator=g, dtype=dtype)
    kw = dict(radius=radius, strength=3.0, two_pi=6.28)

    def run(fn):
        v, m, c = (t.clone().requires_grad_() for t in (vol, mean, cov))
        out = fn(v, m, c)
        out.backward(grad_out)
        return [out.detach(), v.grad, m.grad, c.grad]

    ref = run(lambda v, m, c: C.gaussian_mask(v, m, c, **kw))
    with poisoned():
        got = run(lambda v, m, c: correlation_ext.gaussian_mask(v, m, c, **kw))
    for name, a, b in zip(["forward", "grad volume", "grad mean", "grad cov"], got, ref):
        assert rel_err(a, b) < TOL[dtype], name
    assert (ref[0] != vol).any() and ref[2].abs().sum() > 0


def test_gaussian_mask_non_finite_parameters(ext):
    """A NaN mean or a zero variance makes the reference's whole slice NaN (its 0 outside the
    window is NaN * 0); the compiled op gives the same pattern, the other slices untouched."""
    vol, mean, cov = mask_inputs(torch.float32, 17)
    mean[1, 0, 0, 1] = math.nan
    cov[1, 2, 3, 0] = 0.0
    ref = C.gaussian_mask(vol, mean, cov)
    with poisoned():
        out = correlation_ext.gaussian_mask(vol, mean, cov)
    assert torch.isnan(ref[1, 0, 0]).all() and torch.isnan(ref[1, 2, 3]).all()
    assert torch.equal(torch.isnan(out), torch.isnan(ref))
    ok = ~torch.isnan(ref)
    assert rel_err(out[ok], ref[ok]) < 1e-5


def test_gaussian_mask_gradcheck(ext):
    vol, mean, cov = mask_inputs(torch.float64, 18, N=1, h=2, w=3, H=6, W=7)
    mean = mean.clamp(0.3, 5.7)  # away from the integer steps of the window
    args = [t.clone().requires_grad_() for t in (vol, mean, cov)]
    assert torch.autograd.gradcheck(lambda v, m, c: correlation_ext.gaussian_mask(v, m, c, radius=2), args)


def test_dispatch_per_op_when_a_build_lacks_a_kernel(ext, monkeypatch):
    """An op whose function a built module lacks (the CUDA build has no ba_schur) runs the
    reference, and doctor's table says so for that op only."""
    import types

    monkeypatch.setitem(build._modules, "cpu", types.SimpleNamespace(ba_linearize=None))
    x = torch.zeros(1, 4, 4)
    assert build.use("ba_linearize", x) and not build.use("ba_schur", x)
    impl = build.implementations(build=False)
    assert impl["ba_schur"].startswith("cpu: reference (no kernel in this build)")
    assert impl["ba_linearize"].startswith("cpu: C++ extension")


# -- dense BA -------------------------------------------------------------------------------

def ba_inputs(dtype, seed, per_edge_intr=False, P=6, h=12, w=20):
    """The planar inputs of ``ba._linearize``: noisy reprojections as targets, random weights,
    a few non-finite targets and weights, one edge partly behind the camera."""
    poses, disps, intr, g = random_scene(P, h, w, torch.float64, seed, step=0.15)
    ii, jj = torch.meshgrid(torch.arange(P), torch.arange(P), indexing="ij")
    keep = (ii != jj) & ((ii - jj).abs() <= 3)
    ii, jj = ii[keep], jj[keep]
    E = len(ii)
    targets = projective.projective_transform(poses, disps, intr, ii, jj).coords
    targets = targets + 0.5 * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    weights = torch.rand(targets.shape, generator=g, dtype=torch.float64)
    targets[0, 0, 0, 0] = math.nan
    weights[1, 2, 3, 1] = math.inf
    noisy = se3.retr(0.02 * torch.randn(P, 6, generator=g, dtype=torch.float64), poses)
    disps = disps * (1 + 0.1 * torch.randn(disps.shape, generator=g, dtype=torch.float64))
    disps[2, :2] = -2.0  # points behind the camera: invalid
    planar = lambda t: t.reshape(E, h * w, 2).transpose(1, 2).contiguous().to(dtype)  # noqa: E731
    intr = intr[None]
    if per_edge_intr:
        intr = intr * (1 + 0.05 * torch.rand(E, 1, generator=g, dtype=torch.float64))
    return (noisy.to(dtype), disps.to(dtype), intr.to(dtype), planar(targets), planar(weights),
            ii, jj)


def reference_linearize(args, huber, depth, nk=0):
    poses, disps, intr, targets, weights, ii, jj = args
    with build.reference_only():
        return ba._linearize(poses, disps, intr, targets.clone(), weights.clone(), ii, jj,
                             ba.BAOptions(huber=huber), depth, ba._Workspace(disps.dtype, disps.device),
                             nk)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("huber", [None, 1.0, 0.0])
@pytest.mark.parametrize("depth", [True, False])
def test_ba_linearize(ext, dtype, huber, depth):
    args = ba_inputs(dtype, seed=6, per_edge_intr=huber == 1.0)
    ref = reference_linearize(args, huber, depth)
    with poisoned():
        Ad, Hjj, gj, Eij, Cz, bz = ba_ext.ba_linearize(*args, huber=huber, depth=depth)
    assert rel_err(Ad, ref.Ad) < 1e-12
    for name, a, b in (("Hjj", Hjj, ref.Hjj), ("gj", gj, ref.gj)):
        assert a.dtype == torch.float64
        assert rel_err(a, b, SUM_FLOOR) < TOL[dtype], name
    if depth:
        for name, a, b in (("Eij", Eij, ref.Eij), ("Cz", Cz, ref.Cz), ("bz", bz, ref.bz)):
            assert rel_err(a, b, SUM_FLOOR) < TOL[dtype], name
    else:
        assert Eij is None and Cz is None and bz is None


def test_ba_linearize_negative_weights(ext):
    """Negative confidences take the reference's explicit-W branch; same function."""
    args = list(ba_inputs(torch.float32, seed=7))
    args[4] = args[4] - 0.2
    ref = reference_linearize(args, None, True)
    with poisoned():
        _, Hjj, gj, Eij, Cz, bz = ba_ext.ba_linearize(*args, huber=None, depth=True)
    for a, b in ((Hjj, ref.Hjj), (gj, ref.gj), (Eij, ref.Eij), (Cz, ref.Cz), (bz, ref.bz)):
        assert rel_err(a, b) < 1e-5


FOCAL_PIECES = ("Hjj", "gj", "Eij", "Cz", "bz", "Hjf", "Hff", "gf", "Ef", "chi2")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("huber", [None, 1.0, 0.0])
@pytest.mark.parametrize("depth", [True, False])
@pytest.mark.parametrize("nk", [1, 2])
@pytest.mark.parametrize("negative", [False, True])
def test_ba_linearize_focal(ext, dtype, huber, depth, nk, negative):
    """With free log-focals (calibrating_ba's linearisation): the focal pieces and the others,
    against the reference's; negative weights take its explicit-W branch."""
    args = list(ba_inputs(dtype, seed=6, per_edge_intr=huber == 1.0))
    if negative:
        args[4] = args[4] - 0.2
    ref = reference_linearize(args, huber, depth, nk)
    with poisoned():
        out = ba._Linearization(*ba_ext.ba_linearize(*args, huber=huber, depth=depth, nk=nk))
    assert rel_err(out.Ad, ref.Ad) < 1e-12
    # float32: as accurate as the reference (assert_as_accurate); float64: TOL.  The extension sums
    # blocks of pixels in the input dtype and then in double, the reference whole edges
    exact = reference_linearize([a.double() for a in args[:5]] + args[5:], huber, depth, nk)
    for name in FOCAL_PIECES:
        a, b = getattr(out, name), getattr(ref, name)
        if b is None:  # the per-pixel depth pieces without depth
            assert not depth and a is None, name
            continue
        if dtype == torch.float32:
            assert_as_accurate(name, a, b, getattr(exact, name), SUM_FLOOR)
        else:
            assert rel_err(a, b, SUM_FLOOR) < TOL[dtype], name
    assert out.Hjf.shape == (len(args[5]), 6, nk) and out.Hff.dtype == torch.float64
    assert torch.equal(out.nobs, ref.nobs) and out.nobs.dtype == torch.float64
    if huber != 0.0:  # (Huber 0 zeroes every weight) some of each edge's weights count, not all
        assert (out.nobs > 0).all() and (out.nobs < args[4][0].numel()).any()


def ba_scene(P, seed, near, shuffle=False, h=12, w=20):
    """A float64 BA problem: a random scene, edges ``0 < |i-j| <= near`` (in random order with
    ``shuffle``), noisy reprojections as targets and random weights."""
    poses, disps, intr, g = random_scene(P, h, w, torch.float64, seed=seed, step=0.15)
    ii, jj = torch.meshgrid(torch.arange(P), torch.arange(P), indexing="ij")
    keep = (ii != jj) & ((ii - jj).abs() <= near)
    ii, jj = ii[keep], jj[keep]
    if shuffle:
        order = torch.randperm(len(ii), generator=g)
        ii, jj = ii[order], jj[order]
    targets = projective.projective_transform(poses, disps, intr, ii, jj).coords
    targets = targets + 0.3 * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    weights = torch.rand(targets.shape, generator=g, dtype=torch.float64)
    return poses, disps, intr, ii, jj, targets, weights, g


def test_dense_ba_with_compiled_linearization(ext, monkeypatch):
    """``dense_ba`` with the compiled linearisation in place of the torch one gives the same
    poses and depths (the drop-in the BA's dispatch relies on)."""
    P = 8
    poses, disps, intr, ii, jj, targets, weights, g = ba_scene(P, seed=8, near=2)
    noisy = se3.retr(0.01 * torch.randn(P, 6, generator=g, dtype=torch.float64), poses)
    f32 = lambda t: t.to(torch.float32)  # noqa: E731
    pb = dict(poses=f32(noisy), disps=f32(disps * 1.05), intrinsics=f32(intr), targets=f32(targets),
              weights=f32(weights), eta=1e-3, ii=ii, jj=jj, t0=1, t1=P)
    with build.reference_only():
        p_ref, d_ref = ba.dense_ba(**pb)
    use = build.use  # the torch Schur step, so that _linearize's own dispatch runs compiled
    monkeypatch.setattr(build, "use", lambda op, *t: op != "ba_schur" and use(op, *t))
    calls = []
    linearize = ba_ext.ba_linearize
    monkeypatch.setattr(ba_ext, "ba_linearize", lambda *a, **kw: calls.append(1) or linearize(*a, **kw))
    with poisoned():
        p, d = ba.dense_ba(**pb)
    assert len(calls) == 2  # both iterations ran the compiled linearisation
    with build.reference_only():  # float32 solves: as accurate as the reference's
        p64, d64 = ba.dense_ba(**as_float64(pb))
    assert_as_accurate("poses", p, p_ref, p64)
    assert_as_accurate("disps", d, d_ref, d64)


def missing_sensor_depth(disps: torch.Tensor) -> torch.Tensor:
    """The scene's inverse depth as a sensor's, missing (0) on every third row."""
    sens = disps.clone()
    sens[:, ::3] = 0
    return sens


def record_solves(monkeypatch) -> list:
    """The ``(S, rhs)`` of every pose solve ``ba._solve`` is handed from now on, in order."""
    solves = []
    solve = ba._solve
    monkeypatch.setattr(ba, "_solve", lambda S, rhs, lm, ep: solves.append(
        (S.clone(), rhs.clone())) or solve(S, rhs, lm, ep))
    return solves


def assert_calibrated_like(out, ref, pb: dict, dtype) -> None:
    """``calibrating_ba``'s poses, depths, intrinsics and focal deviation ``out`` against the
    reference's ``ref`` for the inputs ``pb``: float32 as accurate as the reference (against its
    float64 run), float64 within TOL."""
    names = ("poses", "disps", "intrinsics", "log_std")
    outs, refs = [*out[:3], out[3].log_std], [*ref[:3], ref[3].log_std]
    if dtype == torch.float32:
        with build.reference_only():
            exact = ba.calibrating_ba(**as_float64(pb))
        for name, a, b, x in zip(names, outs, refs, [*exact[:3], exact[3].log_std]):
            assert_as_accurate(name, a, b, x)
    else:
        for name, a, b in zip(names, outs, refs):
            assert rel_err(a, b) < TOL[dtype], name


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("free, huber", [("focal", None), ("fxfy", 1.0)])
def test_calibrating_ba_with_compiled_linearization(ext, dtype, free, huber, monkeypatch):
    """``calibrating_ba`` with the compiled linearisation (free focals) and the torch Schur step
    gives the reference's poses, depths, intrinsics and focal deviation."""
    P = 8
    poses, disps, intr, ii, jj, targets, weights, g = ba_scene(P, seed=11, near=3, shuffle=True)
    noisy = se3.retr(0.01 * torch.randn(P, 6, generator=g, dtype=torch.float64), poses)
    k0 = intr * torch.tensor([1.03, 0.98, 1.0, 1.0], dtype=torch.float64)
    cast = lambda t: t.to(dtype)  # noqa: E731
    pb = dict(poses=cast(noisy), disps=cast(disps * 1.05), intrinsics=cast(k0),
              targets=cast(targets), weights=cast(weights), eta=1e-3, ii=ii, jj=jj, t0=1, t1=P,
              options=ba.BAOptions(iters=2, huber=huber), free=free)
    with build.reference_only():
        ref = ba.calibrating_ba(**pb)
    use = build.use  # the torch Schur step, so that _linearize's own dispatch runs compiled
    monkeypatch.setattr(build, "use", lambda op, *t: op != "ba_schur" and use(op, *t))
    nks = []
    linearize = ba_ext.ba_linearize
    monkeypatch.setattr(ba_ext, "ba_linearize", lambda *a, **kw: nks.append(a[-1]) or linearize(*a, **kw))
    with poisoned():
        out = ba.calibrating_ba(**pb)
    assert nks == [projective.FOCAL_PARAMS[free]] * 2  # both iterations ran compiled
    assert (out[2][:2] / pb["intrinsics"][:2] - 1).abs().min() > 5e-3  # the focal moved
    # float32: the torch Schur step amplifies the linearisations' rounding (one sums in double,
    # one not)
    assert_calibrated_like(out, ref, pb, dtype)


@pytest.mark.parametrize("keep_rows", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", ["window", "all_free", "fixed_tail", "sensor", "motion_only",
                                  "huber_edge_intrinsics", "negative_weights"])
def test_ba_schur(ext, dtype, case, keep_rows, monkeypatch):
    """The compiled pose system with the depths eliminated and the back-substitution: the matrix
    and right-hand side handed to the pose solve, and the step, against the torch reference
    (which reorders the edges by depth frame; the compiled one keeps them in place), with the
    edges' E rows kept for the back-substitution or linearised again there."""
    if not keep_rows:
        monkeypatch.setattr(ba, "KEEP_ROWS_MB", 0)
    P, h, w = 8, 12, 20
    poses, disps, intr, ii, jj, targets, weights, g = ba_scene(P, seed=9, near=3, shuffle=True)
    noisy = se3.retr(0.01 * torch.randn(P, 6, generator=g, dtype=torch.float64), poses)
    eta = 1e-3 * (1 + torch.rand(P, h, w, generator=g, dtype=torch.float64))
    cast = lambda t: t.to(dtype)  # noqa: E731
    t0, t1 = {"window": (1, P), "all_free": (0, P), "fixed_tail": (2, 6)}.get(case, (1, P))
    pb = dict(poses=cast(noisy), disps=cast(disps * 1.05), intrinsics=cast(intr),
              targets=cast(targets), weights=cast(weights), eta=cast(eta), ii=ii, jj=jj, t0=t0,
              t1=t1, options=ba.BAOptions(iters=2, motion_only=case == "motion_only"))
    if case == "huber_edge_intrinsics":
        pb["options"] = ba.BAOptions(iters=2, huber=1.0)
        scale = 1 + 0.05 * torch.rand(len(ii), 1, generator=g, dtype=torch.float64)
        pb["intrinsics"] = cast(intr[None] * scale)
    if case == "negative_weights":  # a few rows (all negative, C^-1 is badly conditioned:
        pb["weights"][::5, :2] = -0.3  # in float32 a second step drifts past 1e-5)
        pb["options"] = ba.BAOptions(iters=1)
    if case == "sensor":
        pb["disps_sens"] = cast(missing_sensor_depth(disps))
    solves = record_solves(monkeypatch)
    with build.reference_only():
        p_ref, d_ref = ba.dense_ba(**pb)
    with poisoned():
        assert build.use("ba_schur", torch.zeros(1, dtype=torch.float64))
        p, d = ba.dense_ba(**pb)
    # two iterations each, the second reusing the compiled buffers; in float32 its inputs already
    # differ by rounding, which the small gradient of the second step amplifies past 1e-5
    assert len(solves) == 2 * pb["options"].iters
    for it, ((S_ref, r_ref), (S, r)) in enumerate(zip(solves[:len(solves) // 2], solves[len(solves) // 2:])):
        assert S.shape == S_ref.shape == (6 * (t1 - t0),) * 2
        if it == 0 or dtype == torch.float64:
            assert rel_err(S, S_ref, SUM_FLOOR) < TOL[dtype] and rel_err(r, r_ref, SUM_FLOOR) < TOL[dtype], it
    if dtype == torch.float32:  # as accurate as the reference, against its float64 run
        with build.reference_only():
            p64, d64 = ba.dense_ba(**as_float64(pb))
        assert_as_accurate("poses", p, p_ref, p64)
        assert_as_accurate("disps", d, d_ref, d64)
    else:
        for name, a, b in (("poses", p, p_ref), ("disps", d, d_ref)):
            assert rel_err(a, b) < TOL[dtype], name
    assert (p != pb["poses"]).any() and (case == "motion_only") == bool((d == pb["disps"]).all())


@pytest.mark.parametrize("keep_rows", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("free, case", [("focal", "window"), ("fxfy", "window"),
                                        ("focal", "all_free"), ("fxfy", "fixed_tail"),
                                        ("focal", "sensor_huber"), ("fxfy", "poses_fixed")])
def test_ba_schur_focal(ext, dtype, free, case, keep_rows, monkeypatch):
    """``calibrating_ba`` on the compiled system bordered by the free log-focals: the bordered
    matrix and right-hand side handed to the solve, and the poses, depths, intrinsics and focal
    deviation after two steps, against the torch reference's (E rows kept or linearised again)."""
    if not keep_rows:
        monkeypatch.setattr(ba, "KEEP_ROWS_MB", 0)
    P, h, w = 8, 12, 20
    poses, disps, intr, ii, jj, targets, weights, g = ba_scene(P, seed=12, near=3, shuffle=True)
    noisy = se3.retr(0.01 * torch.randn(P, 6, generator=g, dtype=torch.float64), poses)
    k0 = intr * torch.tensor([1.03, 0.98, 1.0, 1.0], dtype=torch.float64)
    cast = lambda t: t.to(dtype)  # noqa: E731
    t0, t1 = {"all_free": (0, P), "fixed_tail": (2, 6), "poses_fixed": (3, 3)}.get(case, (1, P))
    pb = dict(poses=cast(noisy), disps=cast(disps * 1.05), intrinsics=cast(k0),
              targets=cast(targets), weights=cast(weights), eta=1e-3, ii=ii, jj=jj, t0=t0, t1=t1,
              options=ba.BAOptions(iters=2, huber=1.0 if case == "sensor_huber" else None),
              free=free)
    if case == "sensor_huber":
        pb["disps_sens"] = cast(missing_sensor_depth(disps))
    solves = record_solves(monkeypatch)
    with build.reference_only():
        ref = ba.calibrating_ba(**pb)
    assembled = []
    assemble = ba_ext.ba_assemble
    monkeypatch.setattr(ba_ext, "ba_assemble", lambda *a, **kw: assembled.append(kw["nk"]) or assemble(*a, **kw))
    with poisoned():
        out = ba.calibrating_ba(**pb)
    nk = projective.FOCAL_PARAMS[free]
    assert assembled == [nk] * 2  # both steps ran compiled
    (S_ref, r_ref), (S, r) = solves[0], solves[2]  # the first step's systems
    assert S.shape == S_ref.shape == (6 * (t1 - t0) + nk,) * 2
    assert rel_err(S, S_ref, SUM_FLOOR) < TOL[dtype] and rel_err(r, r_ref, SUM_FLOOR) < TOL[dtype]
    assert (out[2][:2] / pb["intrinsics"][:2] - 1).abs().min() > 1e-3  # the focal moved
    assert_calibrated_like(out, ref, pb, dtype)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ba_schur_depth_only(ext, dtype):
    """Every pose fixed (F = 0): the compiled step moves the depths only, as the reference."""
    poses, disps, intr, ii, jj, targets, weights, _ = ba_scene(6, seed=10, near=2)
    pb = dict(poses=poses.to(dtype), disps=(disps * 1.05).to(dtype), intrinsics=intr.to(dtype),
              targets=targets.to(dtype), weights=weights.to(dtype), eta=1e-3, ii=ii, jj=jj,
              t0=3, t1=3)
    with build.reference_only():
        p_ref, d_ref = ba.dense_ba(**pb)
    with poisoned():
        p, d = ba.dense_ba(**pb)
    assert torch.equal(p, pb["poses"]) and torch.equal(p_ref, pb["poses"])
    assert rel_err(d, d_ref) < TOL[dtype] and not torch.equal(d, pb["disps"])


def test_ba_schur_rows_kept_or_linearised_again_agree(ext, monkeypatch):
    """The back-substitution from the kept E rows and from each frame linearised again does the
    same arithmetic: the same poses and depths after two steps, to float64 rounding."""
    poses, disps, intr, ii, jj, targets, weights, g = ba_scene(8, seed=9, near=3, shuffle=True)
    pb = dict(poses=se3.retr(0.01 * torch.randn(8, 6, generator=g, dtype=torch.float64), poses),
              disps=disps * 1.05, intrinsics=intr, targets=targets, weights=weights, eta=1e-3,
              ii=ii, jj=jj, t0=1, t1=8, options=ba.BAOptions(iters=2, huber=1.0))
    with poisoned():
        kept = ba.dense_ba(**pb)
        monkeypatch.setattr(ba, "KEEP_ROWS_MB", 0)
        again = ba.dense_ba(**pb)
    for a, b in zip(kept, again):
        assert rel_err(a, b) < 1e-12 and not torch.equal(a, pb["poses"] if a.dim() == 2 else pb["disps"])


# -- the point-to-plane term ------------------------------------------------------------------

def p2p_scene(dtype, seed: int, P: int = 5, h: int = 20, w: int = 24):
    """Sensor surfaces of ``P`` views of a box room (floor, back and side walls: planes, creases
    and a depth edge), with sensor noise and holes (a depth-less block and random missing
    pixels: taps without normals), poses a little apart, and every edge between them:
    ``(poses, surfaces, intrinsics, ii, jj)`` in ``dtype``."""
    poses, _, intr, g = random_scene(P, h, w, torch.float64, seed=seed, step=0.05)
    planes = [((0.0, 1.0, 0.0), 0.6), ((0.0, 0.0, 1.0), 3.0), ((1.0, 0.0, 0.0), 1.0),
              ((-1.0, 0.0, 0.0), 1.2)]
    sens = torch.stack([plane_inverse_depth(p, planes, intr, h, w) for p in poses])
    sens *= 1 + 0.002 * torch.randn(P, h, w, generator=g, dtype=torch.float64)
    sens[:, 3:6, 4:8] = 0.0
    sens[torch.rand(P, h, w, generator=g, dtype=torch.float64) < 0.01] = 0.0
    intr = intr.to(dtype)
    frames = torch.arange(P)
    surf = point_to_plane.surfaces(sens.to(dtype), intr, SensorOptions(), frames)
    ii, jj = torch.meshgrid(frames, frames, indexing="ij")
    keep = ii != jj
    return poses.to(dtype), surf, intr, ii[keep], jj[keep]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("nk", [0, 1, 2])
def test_point_to_plane_linearize(ext, dtype, nk):
    """The compiled term's pieces are the reference's: the same pixel pairs kept on every edge
    (several hundred, some dropped at the holes, the border and the gate), the sums in float64
    (the reference's in the input dtype: float32 held to as accurate as it)."""
    poses, surf, intr, ii, jj = p2p_scene(dtype, seed=11)
    args = (poses, surf, intr, ii, jj, 3e-3, 0.05, nk)
    with build.reference_only():
        ref = point_to_plane.linearize(*args)
    with poisoned():
        out = point_to_plane_ext.linearize(*args)
    exact = point_to_plane.linearize(poses.double(), point_to_plane.Surfaces(
        surf.source.double(), surf.sample.double(), surf.target.double(), surf.shape, surf.row),
        intr.double(), ii, jj, 3e-3, 0.05, nk)
    assert torch.equal(out.pairs, ref.pairs) and int(ref.pairs.min()) > 0
    assert int(ref.pairs.max()) < surf.sample.shape[2]  # some of each edge's pairs are dropped
    assert rel_err(out.Ad, ref.Ad) < 1e-12
    names = ("Hjj", "gj") + (("Hjf", "Hff", "gf") if nk else ())
    for name in names:
        a, b = getattr(out, name), getattr(ref, name)
        assert a.dtype == torch.float64 and a.shape == b.shape, name
        if dtype == torch.float32:
            assert_as_accurate(name, a, b, getattr(exact, name), SUM_FLOOR)
        else:
            assert rel_err(a, b, SUM_FLOOR) < TOL[dtype], name
    if not nk:
        assert out.Hjf is None and out.Hff is None and out.gf is None



# -- the tracks' warp field -------------------------------------------------------------------

def test_lattice_interp(ext):
    """A random lattice at columns and rows inside it, on its points, and beyond it on both
    sides (clamped)."""
    g = torch.Generator().manual_seed(4)
    grid = 100 * torch.randn(3, 7, 9, generator=g)
    cols = torch.cat([torch.rand(40, generator=g) * 12 - 2, torch.arange(9.0)])
    rows = torch.cat([torch.rand(30, generator=g) * 10 - 2, torch.arange(7.0)])
    ref = lattice.interpolate(grid, cols, rows)
    with poisoned():
        out = lattice_ext.interpolate(grid, cols, rows)
    assert out.shape == (3, 37, 49)
    assert rel_err(out, ref) < TOL[torch.float32]
    # on the lattice's own points, its values; beyond it, the edge's
    torch.testing.assert_close(out[:, 30:, 40:], grid, rtol=0, atol=1e-4)
    left = cols[:40] < 0
    torch.testing.assert_close(out[:, 30:, :40][:, :, left], grid[:, :, :1].expand(-1, -1, int(left.sum())),
                               rtol=0, atol=1e-4)

def test_a_killed_build_does_not_lock_the_cache_forever(tmp_path):
    """torch's build lock is a plain file: a build killed mid-way leaves it, and every later
    build would wait for it forever.  Under the OS lock no build is running, so it goes."""
    (tmp_path / "lock").touch()
    with build._build_lock(tmp_path):
        assert not (tmp_path / "lock").exists()


def test_another_checkout_of_the_same_sources_loads_the_build(tmp_path, monkeypatch):
    """Two checkouts of the same ``csrc/`` (a CI clone and a working tree) share the cache: the
    second loads the first one's build instead of compiling again (the build names copies of the
    sources inside its folder; with the checkouts' own paths, torch's build.ninja changed and
    everything was rebuilt at each switch)."""
    try:
        build.module("cpu")
    except build.ExtensionUnavailable as e:
        pytest.skip(f"the CPU ops are not built here: {e}")
    root = build.csrc_dir()
    srcs, headers = build._sources("cpu", root)
    digest = build._digest("cpu", srcs + headers)
    ran = build.cache_dir() / f"ext-cpu-{digest}" / ".ninja_log"  # a line per command ninja ran
    before = ran.read_text()
    other = tmp_path / "checkout" / "csrc"
    shutil.copytree(root, other)
    monkeypatch.setattr(build, "csrc_dir", lambda: other)
    assert build._build("cpu") is not None
    assert ran.read_text() == before
