"""Dense BA recovers ground truth from exact targets and stays finite on degenerate input."""

import pytest
import torch

from lgu_recon.geometry import projective, se3
from lgu_recon.config.options import BAOptions
from lgu_recon.ops.ba import _damped_cholesky, _solve, calibrating_ba, dense_ba

H, W = 12, 16
INTR = torch.tensor([14.0, 14.0, 7.5, 5.5], dtype=torch.float64)


def make_problem(P=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    xi = torch.zeros(P, 6, dtype=torch.float64)
    xi[:, 0] = -0.15 * torch.arange(P)  # sideways walk: parallax
    xi[:, 2] = -0.05 * torch.arange(P)
    xi[:, 3:] = 0.02 * torch.randn(P, 3, generator=g, dtype=torch.float64)
    poses = se3.exp(xi)
    depth = 2.0 + torch.rand(P, H, W, generator=g, dtype=torch.float64)
    disps = 1.0 / depth
    ii, jj = torch.meshgrid(torch.arange(P), torch.arange(P), indexing="ij")
    keep = ii != jj
    ii, jj = ii[keep], jj[keep]
    targets = projective.projective_transform(poses, disps, INTR, ii, jj).coords
    weights = torch.ones_like(targets)
    return poses, disps, ii, jj, targets, weights, g


def test_recovers_poses_and_depth():
    poses, disps, ii, jj, targets, weights, g = make_problem()
    init_p = poses.clone()
    init_p[2:] = se3.retr(0.03 * torch.randn(3, 6, generator=g, dtype=torch.float64), poses[2:])
    init_d = disps * (1 + 0.1 * torch.randn(disps.shape, generator=g, dtype=torch.float64))
    p, d = init_p, init_d
    for _ in range(10):
        p, d = dense_ba(p, d, INTR, targets, weights, 1e-4, ii, jj, t0=2, t1=5,
                        options=BAOptions(iters=2, lm=1e-4, ep=1e-4))
    # measured 5.6e-17, float rounding
    assert se3.log(se3.compose(p, se3.inv(poses))).abs().max() < 1e-12
    assert (d - disps).abs().max() < 1e-12  # measured 8.9e-16, float rounding
    err0 = se3.log(se3.compose(init_p, se3.inv(poses))).abs().max()
    assert err0 > 0.040  # the start really was off: measured 0.060


def test_fixed_window_untouched():
    poses, disps, ii, jj, targets, weights, g = make_problem()
    init_p = se3.retr(0.02 * torch.randn(5, 6, generator=g, dtype=torch.float64), poses)
    p, _ = dense_ba(init_p, disps, INTR, targets, weights, 1e-4, ii, jj, t0=3, t1=5)
    assert torch.equal(p[:3], init_p[:3])
    assert not torch.equal(p[3:], init_p[3:])


def test_motion_only_recovers_pose():
    poses, disps, ii, jj, targets, weights, g = make_problem()
    init_p = poses.clone()
    init_p[4] = se3.retr(0.03 * torch.randn(6, generator=g, dtype=torch.float64), poses[4])
    p, d = init_p, disps
    for _ in range(5):
        p, d = dense_ba(p, d, INTR, targets, weights, 0.0, ii, jj, t0=4, t1=5,
                        options=BAOptions(motion_only=True, ep=1e-4))
    assert torch.equal(d, disps)
    # measured 2.2e-17, float rounding
    assert se3.log(se3.compose(p[4], se3.inv(poses[4]))).abs().max() < 1e-12


def test_sensor_prior_pulls_depth():
    poses, disps, ii, jj, targets, weights, g = make_problem()
    zero_w = torch.zeros_like(weights)
    sens = disps * 1.2
    d = disps
    for _ in range(20):
        _, d = dense_ba(poses, d, INTR, targets, zero_w, 1e-3, ii, jj, 1, 5, disps_sens=sens)
    assert torch.allclose(d, sens, rtol=1e-12, atol=0)  # measured 0 difference, float rounding


def test_zero_weights_and_no_parallax_are_finite():
    poses, disps, ii, jj, targets, weights, _ = make_problem()
    p, d = dense_ba(poses, disps, INTR, targets, torch.zeros_like(weights), 1e-7, ii, jj, 1, 5)
    # measured 0 difference for both, float rounding
    assert torch.allclose(p, poses, rtol=0, atol=1e-12)
    assert torch.allclose(d, disps, rtol=0, atol=1e-12)
    still = se3.identity((5,), dtype=torch.float64)  # camera never moves: depth unobservable
    coords = projective.projective_transform(still, disps, INTR, ii, jj).coords
    p, d = dense_ba(still, disps, INTR, coords, weights, 1e-7, ii, jj, 1, 5)
    assert torch.isfinite(p).all() and torch.isfinite(d).all()
    nan_t = targets.clone()
    nan_t[0, 0, 0] = float("nan")
    p, d = dense_ba(poses, disps, INTR, nan_t, weights, 1e-4, ii, jj, 1, 5)
    assert torch.isfinite(p).all() and torch.isfinite(d).all()


def test_huber_rejects_outliers():
    poses, disps, ii, jj, targets, weights, g = make_problem()
    bad = targets.clone()
    mask = torch.rand(bad.shape[:-1], generator=g) < 0.1
    bad[mask] += 4.0 * torch.randn(int(mask.sum()), 2, generator=g, dtype=torch.float64)
    init_p = poses.clone()
    init_p[2:] = se3.retr(0.02 * torch.randn(3, 6, generator=g, dtype=torch.float64), poses[2:])

    def run(huber):
        p, d = init_p, disps
        for _ in range(30):
            p, d = dense_ba(p, d, INTR, bad, weights, 1e-3, ii, jj, 2, 5,
                            options=BAOptions(huber=huber, ep=1e-4))
        return se3.log(se3.compose(p, se3.inv(poses)))[2:, :3].norm(dim=-1).max()

    assert run(0.1) < 0.013 * run(None)  # measured 0.0021 against 0.229: ratio 0.0092


def _reference_step(poses, disps, intr, targets, weights, eta, ii, jj, t0, t1, opts, sens=None,
                    focal=False):
    """One Gauss-Newton step with explicit dense matrices in float64 (the textbook Schur
    complement), written independently of ``dense_ba``'s blocked implementation; with ``focal``
    one log-focal joins the poses (its column from central differences) and the new intrinsics
    are returned too."""
    from lgu_recon.ops.ba import DISP_MIN, WEIGHT_SCALE

    P, h, w = disps.shape
    E, F, npx = len(ii), t1 - t0, h * w
    rep = projective.projective_transform(poses, disps, intr, ii, jj, jacobian=True)
    res = targets - rep.coords
    wts = WEIGHT_SCALE * weights * rep.valid[..., None]
    if opts.huber is not None:
        norm = res.norm(dim=-1, keepdim=True)
        wts = wts * torch.where(norm > opts.huber, opts.huber / norm, torch.ones_like(norm))
    kx = torch.unique(ii)
    K = len(kx)
    nf = 6 * F + int(focal)  # free poses, then the focal
    nv = nf + K * npx  # variables: those, then the depths of the source frames
    J = torch.zeros(E, npx, 2, nv, dtype=torch.float64)
    if focal:
        c = [projective.projective_transform(poses, disps, projective.scale_focal(
            intr, torch.tensor([s], dtype=torch.float64)), ii, jj).coords for s in (1e-6, -1e-6)]
        J[..., 6 * F] = ((c[0] - c[1]) / 2e-6).reshape(E, npx, 2)
    for e in range(E):
        for side, Jp in ((int(ii[e]), rep.Ji[e]), (int(jj[e]), rep.Jj[e])):
            if t0 <= side < t1:
                J[e, :, :, 6 * (side - t0):6 * (side - t0 + 1)] += Jp.reshape(npx, 2, 6)
        k = int(torch.nonzero(kx == ii[e])[0, 0])
        cols = nf + k * npx + torch.arange(npx)
        J[e, torch.arange(npx), :, cols] = rep.Jz[e].reshape(npx, 2)
    J = J.reshape(-1, nv)
    Wd = wts.reshape(-1)
    Hf = J.T @ (Wd[:, None] * J)
    g = J.T @ (Wd * res.reshape(-1))
    Hpp, Hpd, Hdd = Hf[:nf, :nf], Hf[:nf, nf:], Hf[nf:, nf:]
    gp, gd = g[:nf], g[nf:]
    Cd = torch.diagonal(Hdd) + eta[kx].reshape(-1) + 1e-7
    if sens is not None:
        has = (sens[kx] > 0).to(torch.float64).reshape(-1)
        Cd = Cd + opts.sensor_weight * has
        gd = gd - opts.sensor_weight * has * (disps[kx] - sens[kx]).reshape(-1)
    assert torch.count_nonzero(Hdd - torch.diag(torch.diagonal(Hdd))) == 0  # depths decouple
    S = Hpp - Hpd @ (Hpd.T / Cd[:, None])
    rhs = gp - Hpd @ (gd / Cd)
    S = S + torch.diag(opts.ep + opts.lm * torch.diagonal(S))
    dx = torch.linalg.solve(S, rhs)
    dz = (gd - Hpd.T @ dx) / Cd
    p, d = poses.clone(), disps.clone()
    p[t0:t1] = se3.retr(dx[:6 * F].view(F, 6), poses[t0:t1])
    d[kx] = (disps[kx] + dz.view(K, h, w)).clamp(min=DISP_MIN)
    if focal:
        return p, d, projective.scale_focal(intr, dx[6 * F:])
    return p, d


def _noisy_problem(seed=3):
    poses, disps, ii, jj, targets, weights, g = make_problem(P=5, seed=seed)
    keep = torch.tensor([0, 1, 2, 4, 5, 7, 9, 10, 12, 13, 15, 17, 18])  # uneven degrees
    ii, jj, targets = ii[keep], jj[keep], targets[keep]
    targets = targets + 0.3 * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    weights = torch.rand(targets.shape, generator=g, dtype=torch.float64)
    init_p = se3.retr(0.01 * torch.randn(5, 6, generator=g, dtype=torch.float64), poses)
    init_d = disps * (1 + 0.05 * torch.randn(disps.shape, generator=g, dtype=torch.float64))
    eta = 1e-3 * (1 + torch.rand(disps.shape, generator=g, dtype=torch.float64))
    return init_p, init_d, ii, jj, targets, weights, eta, g


def test_step_matches_dense_reference():
    p0, d0, ii, jj, targets, weights, eta, g = _noisy_problem()
    sens = d0 * (1 + 0.1 * torch.rand(d0.shape, generator=g, dtype=torch.float64))
    sens[:, :, :8] = 0
    cases = [(BAOptions(iters=1, ep=1e-3), 1, 5, None),
             (BAOptions(iters=1, huber=0.5), 2, 4, sens),  # fixed poses on both sides
             (BAOptions(iters=1, lm=1e-3, ep=1e-2), 0, 5, None)]  # every pose free
    for opts, t0, t1, s in cases:
        p, d = dense_ba(p0, d0, INTR, targets, weights, eta, ii, jj, t0, t1, opts, disps_sens=s)
        pr, dr = _reference_step(p0, d0, INTR, targets, weights, eta, ii, jj, t0, t1, opts, s)
        assert (p - pr).abs().max() < 1e-10, (t0, t1)  # measured 8.1e-15, float rounding
        # measured 5.3e-15 rel, float rounding
        assert (d - dr).abs().max() < 1e-9 * dr.abs().max(), (t0, t1)
        assert not torch.equal(d, d0)


def test_edge_order_and_float32():
    p0, d0, ii, jj, targets, weights, eta, g = _noisy_problem(seed=4)
    opts = BAOptions(iters=2, huber=1.0)
    p, d = dense_ba(p0, d0, INTR, targets, weights, eta, ii, jj, 1, 5, opts)
    perm = torch.randperm(len(ii), generator=g)
    ps, ds = dense_ba(p0, d0, INTR, targets[perm], weights[perm], eta, ii[perm], jj[perm], 1, 5,
                      opts)
    # measured 4.8e-16 and 1.5e-15 rel: float rounding
    assert (ps - p).abs().max() < 1e-12 and (ds - d).abs().max() < 1e-12 * d.abs().max()
    f32 = [x.float() for x in (p0, d0, INTR, targets, weights, eta)]
    p32, d32 = dense_ba(*f32[:5], f32[5], ii, jj, 1, 5, opts)
    assert p32.dtype == d32.dtype == torch.float32
    assert (p32.double() - p).abs().max() < 1e-6  # measured 1.2e-7, float32 rounding
    # measured 5.6e-7 rel, float32 rounding
    assert (d32.double() - d).abs().max() < 5e-6 * d.abs().max()


def test_motion_only_matches_pose_only_reference():
    p0, d0, ii, jj, targets, weights, eta, _ = _noisy_problem(seed=5)
    opts = BAOptions(iters=1, motion_only=True, ep=1e-3)
    p, d = dense_ba(p0, d0, INTR, targets, weights, eta, ii, jj, 2, 5, opts)
    assert torch.equal(d, d0)
    rep = projective.projective_transform(p0, d0, INTR, ii, jj, jacobian=True)
    res = (targets - rep.coords).reshape(len(ii), -1)
    wts = (1e-3 * weights * rep.valid[..., None]).reshape(len(ii), -1)
    J = torch.zeros(len(ii), res.shape[1], 18, dtype=torch.float64)
    for e in range(len(ii)):
        for side, Jp in ((int(ii[e]), rep.Ji[e]), (int(jj[e]), rep.Jj[e])):
            if 2 <= side < 5:
                J[e, :, 6 * (side - 2):6 * (side - 1)] += Jp.reshape(-1, 6)
    J, wts, res = J.reshape(-1, 18), wts.reshape(-1), res.reshape(-1)
    Hm = J.T @ (wts[:, None] * J)
    Hm = Hm + torch.diag(opts.ep + opts.lm * torch.diagonal(Hm))
    dx = torch.linalg.solve(Hm, J.T @ (wts * res))
    # measured 3.5e-15, float rounding
    assert (p[2:] - se3.retr(dx.view(3, 6), p0[2:])).abs().max() < 1e-10
    assert torch.equal(p[:2], p0[:2])


def _walk(P, rotation, seed=0, noise=0.0):
    """Poses walking sideways and forward, each turned by ``rotation`` (rad, random axes), with
    its exact or noisy reprojections as targets."""
    g = torch.Generator().manual_seed(seed)
    xi = torch.zeros(P, 6, dtype=torch.float64)
    xi[:, 0] = -0.15 * torch.arange(P)
    xi[:, 2] = -0.05 * torch.arange(P)
    xi[:, 3:] = rotation * torch.randn(P, 3, generator=g, dtype=torch.float64)
    poses = se3.exp(xi)
    disps = 1.0 / (2.0 + torch.rand(P, H, W, generator=g, dtype=torch.float64))
    ii, jj = torch.meshgrid(torch.arange(P), torch.arange(P), indexing="ij")
    keep = ii != jj
    ii, jj = ii[keep], jj[keep]
    targets = projective.projective_transform(poses, disps, INTR, ii, jj).coords
    targets = targets + noise * torch.randn(targets.shape, generator=g, dtype=torch.float64)
    return poses, disps, ii, jj, targets, torch.ones_like(targets), g


@pytest.mark.parametrize("free, start", [("focal", [1.08, 1.08]), ("fxfy", [1.08, 0.95])])
def test_calibrating_ba_recovers_focal(free, start):
    poses, disps, ii, jj, targets, weights, g = _walk(6, 0.02)
    k = INTR.clone()
    k[:2] *= torch.tensor(start, dtype=torch.float64)
    p = se3.retr(0.01 * torch.randn(6, 6, generator=g, dtype=torch.float64), poses)
    p[:2] = poses[:2]  # the gauge, scale included
    d = disps * (1 + 0.05 * torch.randn(disps.shape, generator=g, dtype=torch.float64))
    for _ in range(8):
        p, d, k, fit = calibrating_ba(p, d, k, targets, weights, 1e-4, ii, jj, 2, 6,
                                      BAOptions(iters=2, lm=1e-4, ep=1e-4), free=free)
    # quadratic convergence from 8 % off: measured 1.1e-16 / 7.1e-15 (focal / fxfy) after 8
    # calls, 7.9e-11 / 2.1e-8 after 4: float rounding
    assert (k[:2] / INTR[:2] - 1).abs().max() < 1e-12
    assert torch.equal(k[2:], INTR[2:])  # the principal point stays
    assert se3.log(se3.compose(p, se3.inv(poses))).abs().max() < 1e-12  # measured 1.7e-15
    assert fit.log_std.shape == (projective.FOCAL_PARAMS[free],)


def test_calibrating_step_matches_dense_reference():
    """One step against the textbook Schur complement with focal columns from central differences."""
    p0, d0, ii, jj, targets, weights, eta, g = _noisy_problem(seed=6)
    k0 = INTR.clone()
    k0[:2] *= 1.03
    opts = BAOptions(iters=1, ep=1e-3, huber=0.5)
    p, d, k, _ = calibrating_ba(p0, d0, k0, targets, weights, eta, ii, jj, 1, 5, opts)
    pr, dr, kr = _reference_step(p0, d0, k0, targets, weights, eta, ii, jj, 1, 5, opts, focal=True)
    # the differences' truncation error: measured 9.5e-11, 3.7e-11 rel, 2.1e-10
    assert (p - pr).abs().max() < 1.5e-10
    assert (d - dr).abs().max() < 5.5e-11 * dr.abs().max()
    assert abs(float(k[0] / kr[0]) - 1) < 3.2e-10
    assert abs(float(k[0] / k0[0]) - 1) > 0.010  # it moved: measured 0.0156


def test_focal_deviation_flags_pure_translation():
    """With pure translation the focal is not observed (a longer focal with a proportionally
    shorter sideways motion explains the same flow): its marginal deviation says so."""
    stds = {}
    for rotation in (0.02, 0.0):
        poses, disps, ii, jj, targets, weights, _ = _walk(6, rotation, noise=0.1)
        k = INTR.clone()
        k[:2] *= 1.05
        p, d = poses.clone(), disps.clone()
        for _ in range(6):
            p, d, k, fit = calibrating_ba(p, d, k, targets, weights, 1e-4, ii, jj, 1, 6,
                                          BAOptions(iters=2))
        stds[rotation] = float(fit.log_std[0])
    assert stds[0.0] > 0.17  # measured 0.253
    assert stds[0.02] < 0.025  # measured 0.0165


def test_the_pose_system_is_factored_in_its_own_memory_and_solved_exactly():
    g = torch.Generator().manual_seed(3)
    A = torch.randn(60, 20, dtype=torch.float64, generator=g)
    S = A @ A.T + torch.eye(60, dtype=torch.float64)
    rhs = torch.randn(60, dtype=torch.float64, generator=g)
    damped = S + torch.diag(1e-3 + 1e-2 * torch.diagonal(S))
    expected = torch.linalg.solve(damped, rhs)
    work = S.clone()
    U = _damped_cholesky(work, 1e-2, 1e-3)
    assert U.data_ptr() == work.data_ptr()  # no second matrix of the system's size
    assert torch.allclose(U.mT @ U, damped, atol=1e-10)
    x = _solve(S.clone(), rhs, 1e-2, 1e-3)
    assert float((x - expected).abs().max()) < 1e-10
    # not positive definite: the step is zero, not NaN
    assert float(_solve(-S, rhs, 0.0, 0.0).abs().max()) == 0.0
