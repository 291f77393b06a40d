"""The differentiable training BA takes the inference solver's step and has exact gradients."""

import pytest
import torch

from lgu_recon.geometry import se3
from lgu_recon.config.options import BAOptions
from lgu_recon.ops.ba import dense_ba
from lgu_recon.ops.ba_autograd import dense_ba_autograd
from test_ba import INTR, _noisy_problem, make_problem


@pytest.mark.parametrize("t0,t1,opts", [(1, 5, BAOptions(iters=1, ep=1e-3)),
                                        (2, 4, BAOptions(iters=2)),
                                        (0, 5, BAOptions(iters=1, lm=1e-3, ep=1e-2)),
                                        (5, 5, BAOptions(iters=1))])
def test_matches_inference_solver(t0, t1, opts):
    p0, d0, ii, jj, targets, weights, eta, _ = _noisy_problem()
    p, d = dense_ba(p0, d0, INTR, targets, weights, eta, ii, jj, t0, t1, opts)
    pa, da = dense_ba_autograd(p0, d0, INTR, targets, weights, eta, ii, jj, t0, t1, opts)
    assert (pa - p).abs().max() < 1e-10  # measured 8.2e-15 (worst case), float rounding
    assert (da - d).abs().max() < 1e-9 * d.abs().max()  # measured 5.3e-15 relative, float rounding


def test_recovers_ground_truth():
    poses, disps, ii, jj, targets, weights, g = make_problem(P=4)
    p0 = se3.retr(0.02 * torch.randn(4, 6, generator=g, dtype=torch.float64), poses)
    p0[:2] = poses[:2]
    p, d = dense_ba_autograd(p0, torch.full_like(disps, 0.4), INTR, targets, weights, 1e-4, ii, jj,
                             2, 4, BAOptions(iters=10))
    assert se3.log(se3.compose(p, se3.inv(poses))).norm(dim=-1).max() < 1.5e-6  # measured 1.01e-6
    assert (d - disps).abs().max() < 7.3e-7  # measured 4.87e-7


def test_gradients_match_finite_differences():
    p0, d0, ii, jj, targets, weights, eta, _ = _noisy_problem(seed=6)
    sl = (slice(None), slice(0, 3), slice(0, 4))  # a small grid keeps gradcheck quick
    d0, eta = d0[sl].contiguous(), eta[sl].contiguous()
    targets, weights = targets[:, :3, :4].contiguous(), weights[:, :3, :4].contiguous()
    intr = INTR.clone()
    targets.requires_grad_(True)
    weights.requires_grad_(True)
    eta.requires_grad_(True)

    def f(t, w, e):
        p, d = dense_ba_autograd(p0, d0, intr, t, w, e, ii, jj, 1, 5, BAOptions(iters=2))
        return p, d

    # finite-difference error measured at 0.040 of atol=1e-5, rtol=1e-4 (worst element; 2.6e-6 at
    # most in absolute terms, on large gradients): the same tolerance scaled by 0.059 is 1.5x that
    assert torch.autograd.gradcheck(f, (targets, weights, eta), eps=1e-6, atol=5.9e-7, rtol=5.9e-6)


def test_refuses_inference_only_options():
    p0, d0, ii, jj, targets, weights, eta, _ = _noisy_problem()
    with pytest.raises(ValueError, match="huber"):
        dense_ba_autograd(p0, d0, INTR, targets, weights, eta, ii, jj, 1, 5, BAOptions(huber=1.0))
