"""Dense BA recovers ground truth from exact targets and stays finite on degenerate input."""

import torch

from lgu_recon.geometry import projective, se3
from lgu_recon.ops.ba import BAOptions, dense_ba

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
    assert se3.log(se3.compose(p, se3.inv(poses))).abs().max() < 1e-6
    assert (d - disps).abs().max() < 1e-6
    err0 = se3.log(se3.compose(init_p, se3.inv(poses))).abs().max()
    assert err0 > 1e-2  # the start really was off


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
    assert se3.log(se3.compose(p[4], se3.inv(poses[4]))).abs().max() < 1e-7


def test_sensor_prior_pulls_depth():
    poses, disps, ii, jj, targets, weights, g = make_problem()
    zero_w = torch.zeros_like(weights)
    sens = disps * 1.2
    d = disps
    for _ in range(20):
        _, d = dense_ba(poses, d, INTR, targets, zero_w, 1e-3, ii, jj, 1, 5, disps_sens=sens)
    assert torch.allclose(d, sens, rtol=1e-3)


def test_zero_weights_and_no_parallax_are_finite():
    poses, disps, ii, jj, targets, weights, _ = make_problem()
    p, d = dense_ba(poses, disps, INTR, targets, torch.zeros_like(weights), 1e-7, ii, jj, 1, 5)
    assert torch.allclose(p, poses) and torch.allclose(d, disps)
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

    assert run(0.1) < 0.1 * run(None)
