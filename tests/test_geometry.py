"""SE3 and projective ops against known values and finite differences."""

import math

import pytest
import torch

from lgu_recon.geometry import projective, se3


def random_poses(n, generator, dtype=torch.float64, scale=1.0):
    xi = torch.randn(n, 6, generator=generator, dtype=dtype) * scale
    return se3.exp(xi)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(0)


def test_known_rotation_about_z():
    pose = se3.exp(torch.tensor([0.0, 0, 0, 0, 0, math.pi / 2], dtype=torch.float64))
    # measured 1.1e-16 and 2.2e-16: float rounding
    assert torch.allclose(pose[3:], torch.tensor([0, 0, math.sqrt(0.5), math.sqrt(0.5)],
                                                 dtype=torch.float64), rtol=0, atol=1e-12)
    x = se3.act(pose, torch.tensor([1.0, 0, 0], dtype=torch.float64))
    assert torch.allclose(x, torch.tensor([0.0, 1, 0], dtype=torch.float64), rtol=0, atol=1e-12)


def test_pure_translation_exp():
    pose = se3.exp(torch.tensor([1.0, -2, 3, 0, 0, 0]))
    # measured 0 (float32), float rounding
    assert torch.allclose(pose, torch.tensor([1.0, -2, 3, 0, 0, 0, 1]), rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exp_log_roundtrip(gen, dtype):
    xi = (0.5 * torch.randn(100, 6, generator=gen, dtype=torch.float64)).to(dtype)
    xi[:10] *= 1e-8  # near the identity
    back = se3.log(se3.exp(xi))
    tol = 1e-6 if dtype == torch.float32 else 1e-12  # measured 1.2e-7 and 2.5e-16: float rounding
    assert back.dtype == dtype
    assert torch.allclose(back, xi, atol=tol, rtol=tol)


def test_inverse_and_compose(gen):
    a, b = random_poses(20, gen), random_poses(20, gen)
    ident = se3.compose(a, se3.inv(a))
    # measured 8.9e-16, 5.6e-16 and 1.1e-16: float rounding
    assert torch.allclose(ident, se3.identity((20,), dtype=torch.float64), rtol=0, atol=1e-12)
    Ma, Mb = se3.to_matrix(a), se3.to_matrix(b)
    assert torch.allclose(se3.to_matrix(se3.compose(a, b)), Ma @ Mb, rtol=0, atol=1e-12)
    assert torch.allclose(se3.from_matrix(Ma), torch.where(a[:, 6:] < 0, -a, a), rtol=0,
                          atol=1e-12)


def test_matrix_to_quat_all_branches():
    for axis in range(3):
        phi = torch.zeros(6, dtype=torch.float64)
        phi[3 + axis] = math.pi - 1e-3  # large angles exercise the non-trace branches
        pose = se3.exp(phi)
        back = se3.from_matrix(se3.to_matrix(pose))
        # measured 0, float rounding
        assert torch.allclose(se3.to_matrix(back), se3.to_matrix(pose), rtol=0, atol=1e-12)


def test_adjoint(gen):
    T = random_poses(10, gen)
    xi = torch.randn(10, 6, generator=gen, dtype=torch.float64) * 0.3
    lhs = se3.compose(se3.compose(T, se3.exp(xi)), se3.inv(T))
    rhs = se3.exp((se3.adjoint(T) @ xi[:, :, None])[..., 0])
    # measured 1.3e-15, float rounding
    assert torch.allclose(lhs, torch.where((lhs[:, 6:] * rhs[:, 6:]) < 0, -rhs, rhs), rtol=0,
                          atol=1e-12)
    v = torch.randn(10, 6, generator=gen, dtype=torch.float64)
    expect = (se3.adjoint(T).transpose(-1, -2) @ v[:, :, None])[..., 0]
    assert torch.allclose(se3.adjoint_transpose(T, v), expect, rtol=0, atol=1e-12)  # measured 1.0e-15


def _scene(gen, P=3, h=4, w=5):
    poses = random_poses(P, gen, scale=0.1)
    disps = 0.2 + torch.rand(P, h, w, generator=gen, dtype=torch.float64)
    intr = torch.tensor([5.0, 6.0, 2.0, 1.5], dtype=torch.float64)
    return poses, disps, intr


def test_projection_roundtrip_identity(gen):
    poses, disps, intr = _scene(gen)
    poses[:] = se3.identity((3,), dtype=torch.float64)
    ii = torch.tensor([0, 1])
    r = projective.projective_transform(poses, disps, intr, ii, ii + 1)
    grid = projective.coords_grid(4, 5, dtype=torch.float64)
    assert torch.allclose(r.coords, grid.expand_as(r.coords), rtol=0, atol=1e-12)  # measured 1.1e-16
    assert bool((r.valid == 1).all())


def test_jacobians_finite_differences(gen):
    poses, disps, intr = _scene(gen)
    # frame 0 is only a source and frames 1, 2 only targets, so each perturbation moves one side
    ii, jj = torch.tensor([0, 0]), torch.tensor([1, 2])
    r = projective.projective_transform(poses, disps, intr, ii, jj, jacobian=True)
    eps = 1e-6
    # forward-difference error measured per (side, k): O(eps) truncation, except where the
    # coordinates are linear in the step (j, x and y translation): difference-quotient rounding
    measured = {("i", 0): 5.0e-7, ("j", 0): 6.9e-10, ("i", 1): 9.4e-7, ("j", 1): 3.5e-10,
                ("i", 2): 4.0e-6, ("j", 2): 4.2e-6, ("i", 3): 2.5e-6, ("j", 3): 4.1e-6,
                ("i", 4): 3.1e-6, ("j", 4): 4.4e-6, ("i", 5): 1.1e-6, ("j", 5): 1.6e-6}
    for k in range(6):
        dxi = torch.zeros(6, dtype=torch.float64)
        dxi[k] = eps
        for which, J in (("i", r.Ji), ("j", r.Jj)):
            p = poses.clone()
            idx = ii if which == "i" else jj
            p[idx] = se3.retr(dxi.expand(len(idx), 6), poses[idx])
            c = projective.projective_transform(p, disps, intr, ii, jj).coords
            num = (c - r.coords) / eps
            bound = max(1.5 * measured[which, k], 2e-9)  # 2e-9: rounding of the quotient
            assert torch.allclose(num, J[..., k], rtol=0, atol=bound), (which, k)
    d2 = disps.clone()
    d2[0] += eps
    c = projective.projective_transform(poses, d2, intr, ii, jj).coords
    assert torch.allclose((c - r.coords) / eps, r.Jz, rtol=0, atol=3.4e-7)  # measured 2.3e-7


@pytest.mark.parametrize("n", [1, 2])
def test_focal_jacobians_finite_differences(gen, n):
    poses, disps, intr = _scene(gen)
    ii, jj = torch.tensor([0, 1, 2]), torch.tensor([1, 2, 0])
    E, (h, w) = len(ii), disps.shape[1:]
    Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
    R = se3.quat_to_matrix(Gij[:, 3:])
    rays = projective.planar_rays(intr, h, w, dtype=torch.float64, device=None)
    pl = projective.reproject_planar(Gij, R, disps[ii].reshape(E, -1), rays, intr)
    Jk = torch.empty(E, n, 2, h * w, dtype=torch.float64)
    projective.focal_jacobians_planar(pl, R, rays, Jk)
    eps = 1e-6
    for k in range(n):
        step = torch.zeros(n, dtype=torch.float64)
        step[k] = eps
        c = [projective.projective_transform(poses, disps, projective.scale_focal(intr, s), ii,
                                             jj).coords for s in (step, -step)]
        num = ((c[0] - c[1]) / (2 * eps)).permute(0, 3, 1, 2).reshape(E, 2, -1)
        assert torch.allclose(num, Jk[:, k], rtol=0, atol=1.5e-9), k  # measured 9.5e-10 (n=1), 1.0e-9 (n=2)
    assert Jk.abs().max() > 1.0  # not trivially zero: measured 3.0 (n=1)


def test_points_behind_camera_invalid():
    poses = se3.identity((2,), dtype=torch.float64)
    poses[1, 2] = -20.0  # camera 1 is 20 units behind: points at depth 1 are behind it
    disps = torch.ones(2, 3, 3, dtype=torch.float64)
    r = projective.projective_transform(poses, disps, torch.tensor([2.0, 2, 1, 1], dtype=torch.float64),
                                        torch.tensor([0]), torch.tensor([1]))
    assert bool((r.valid == 0).all())
    assert torch.isfinite(r.coords).all()


def test_induced_flow_translation():
    h, w = 6, 8
    poses = se3.identity((2,), dtype=torch.float64)
    poses[1, 0] = -0.1  # camera moves +0.1 in x: points shift by fx * 0.1 * d pixels
    disps = torch.full((2, h, w), 0.5, dtype=torch.float64)
    intr = torch.tensor([10.0, 10, 4, 3], dtype=torch.float64)
    d = projective.induced_flow(poses, disps, intr, torch.tensor([0]), torch.tensor([1]))
    assert d.item() == pytest.approx(10 * 0.1 * 0.5, rel=1e-12)  # measured exact


def test_jacobians_match_composite_form(gen):
    """The closed-form Jacobians equal proj_jacobian @ act_jacobian (and -Ad^T for Ji), also
    where the depth is clamped (Z < 0.1, replaced by 1) and for per-edge intrinsics."""
    P, h, w = 4, 5, 6
    poses = random_poses(P, gen, scale=0.1)
    poses[1, 2] -= 2.0  # camera 1 is 2 units back: the nearer points end up behind it
    disps = 0.1 + 2 * torch.rand(P, h, w, generator=gen, dtype=torch.float64)
    ii, jj = torch.tensor([0, 1, 2, 3, 0]), torch.tensor([1, 2, 3, 1, 3])
    shared = torch.tensor([5.0, 6.0, 2.0, 1.5], dtype=torch.float64)
    per_edge = shared * (1 + 0.1 * torch.rand(len(ii), 1, generator=gen, dtype=torch.float64))
    for intr in (shared, per_edge):
        r = projective.projective_transform(poses, disps, intr, ii, jj, jacobian=True)
        Gij = se3.compose(poses[jj], se3.inv(poses[ii]))
        k = intr if intr.dim() == 1 else intr[:, None, None, :]
        Xi = projective.iproj(disps[ii], intr)
        Xj = se3.act4(Gij[:, None, None, :], Xi)
        assert bool((Xj[..., 2] < 0.1).any()) and bool((Xj[..., 2] > 0.2).any())
        Jp = projective.proj_jacobian(Xj, k)
        Jj = Jp @ projective.act_jacobian(Xj)
        Ji = -se3.adjoint_transpose(Gij[:, None, None, None, :], Jj)
        e4 = torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(len(ii), 4)
        Jz = (Jp @ se3.act4(Gij, e4)[:, None, None, :, None])[..., 0]
        # measured 1.1e-14, float rounding
        assert torch.allclose(r.coords, projective.proj(Xj, k), rtol=0, atol=1e-12)
        assert torch.equal(r.valid, (Xj[..., 2] > projective.MIN_DEPTH).to(torch.float64))
        for got, want in ((r.Jj, Jj), (r.Ji, Ji), (r.Jz, Jz)):
            assert got.shape == want.shape
            # measured 2.0e-13 abs, 4.1e-15 rel: float rounding
            assert torch.allclose(got, want, atol=1e-12, rtol=1e-12)


def test_autograd_path_matches_planar_path(gen):
    poses, disps, intr = _scene(gen)
    ii, jj = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 2, 0, 2])
    fast = projective.projective_transform(poses, disps, intr, ii, jj)
    d = disps.clone().requires_grad_(True)
    slow = projective.projective_transform(poses, d, intr, ii, jj)
    assert torch.allclose(slow.coords, fast.coords, rtol=0, atol=1e-12)  # measured 1.8e-15
    assert torch.equal(slow.valid, fast.valid)
    slow.coords.sum().backward()
    assert d.grad is not None and float(d.grad.abs().sum()) > 0
