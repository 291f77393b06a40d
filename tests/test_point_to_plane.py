"""The point-to-plane term: poses placed by sensor depth alone, surfaces and their normals."""

import pytest
import torch

from lgu_recon.config.options import BAOptions, SensorOptions
from lgu_recon.geometry import se3
from lgu_recon.ops import point_to_plane
from lgu_recon.ops.ba import calibrating_ba, dense_ba

from helpers.planes import plane_inverse_depth

H, W = 24, 32
INTR = torch.tensor([26.0, 26.0, 15.5, 11.5], dtype=torch.float64)
# a room's corner: floor y = 0.5, back wall z = 3, side wall x = 0.8 (world frame), each plane
# as (normal, offset) with n . X = offset
PLANES = [((0.0, 1.0, 0.0), 0.5), ((0.0, 0.0, 1.0), 3.0), ((1.0, 0.0, 0.0), 0.8)]


def two_views(seed=0):
    g = torch.Generator().manual_seed(seed)
    poses = se3.exp(torch.tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                                  [-0.12, 0.03, 0.05, 0.02, -0.06, 0.01]], dtype=torch.float64))
    sens = torch.stack([plane_inverse_depth(p, PLANES, INTR, H, W) for p in poses])
    return poses, sens, g


def depth_only(offset: list[float]):
    """The two views, the second pose moved by ``offset`` (a twist), both edges between them,
    and flow that weighs nothing: ``(poses, sens, start, ii, jj, targets, weights)``."""
    poses, sens, _ = two_views()
    start = poses.clone()
    start[1] = se3.retr(torch.tensor(offset, dtype=torch.float64), poses[1])
    targets = torch.zeros(2, H, W, 2, dtype=torch.float64)
    return poses, sens, start, torch.tensor([0, 1]), torch.tensor([1, 0]), targets, torch.zeros_like(targets)


@pytest.mark.parametrize("reference", [False, True])
@pytest.mark.parametrize("motion_only", [True, False])
def test_depth_alone_places_a_frame(motion_only, reference, monkeypatch):
    """With no flow weight at all, the sensor depth of two views of a corner (three planes: every
    degree of freedom observed) brings the second pose back from 3 cm and 2 degrees off, in the
    compiled BA (where built) and in the torch reference alike."""
    if reference:
        monkeypatch.setenv("LGU_RECON_EXT", "0")
    poses, sens, start, ii, jj, targets, weights = depth_only([0.02, -0.015, 0.02, 0.02, -0.025, 0.015])
    opts = BAOptions(iters=1, depth_weight=1.0, motion_only=motion_only)
    p, d = start, sens.clone()
    steps = []
    for _ in range(8):
        p, d = dense_ba(p, d, INTR, targets, weights, 1e-4, ii, jj, 1, 2, opts, disps_sens=sens)
        steps.append(float(se3.log(se3.compose(p[1], se3.inv(poses[1]))).norm()))
    # measured 9.3e-4 after the first step, then down about 170x a step to 1.5e-16 (float64):
    # the Jacobians are right (a wrong sign or term diverges or stalls)
    assert steps[-1] < 1e-12
    assert all(b < a / 50 for a, b in zip(steps[:4], steps[1:5]))
    off = dense_ba(start, sens, INTR, targets, weights, 1e-4, ii, jj, 1, 2,
                   BAOptions(iters=8, motion_only=motion_only), disps_sens=sens)[0]
    assert torch.equal(off, start)  # without the term nothing observes the pose


def test_far_pairs_are_not_one_surface():
    """A pose 40 cm off along each plane's normal (beyond the gate of 5 % of the depth, at most
    3 m here) pairs nothing: no pull from surfaces that are not the same."""
    poses, sens, _ = two_views()
    surf = point_to_plane.surfaces(sens, INTR, SensorOptions())
    far = torch.stack([poses[0], se3.retr(torch.tensor([0.4, 0.4, 0.4, 0, 0, 0],
                                                       dtype=torch.float64), poses[1])])
    pp = point_to_plane.linearize(far, surf, INTR, torch.tensor([0]), torch.tensor([1]), 1.0, 0.05)
    assert int(pp.pairs) == 0
    assert torch.count_nonzero(pp.Hjj) == 0


def test_normals_face_the_camera_and_skip_depth_edges():
    poses, sens, _ = two_views()
    surf = point_to_plane.surfaces(sens, INTR, SensorOptions())
    n, X = surf.normals[0], surf.points[0]
    ok = surf.has_normal[0]
    assert ((n * X).sum(0)[ok] < 0).all()
    # the floor's normal in camera 0 (the identity) is -y: points up, towards the camera above it
    floor = ok & (X[1] > 0.499) & (X[1] < 0.501)
    assert floor.sum() > 100  # measured 158
    angle = torch.acos((-n[1, floor]).clamp(max=1.0))
    # measured: all but one exact; that one, next to the crease with the back wall, 0.0105 rad
    # (the crease bends its stencil less than the sensor's noise)
    assert int((angle > 1e-6).sum()) <= 1 and float(angle.max()) < 0.016
    assert ok.sum() > 0.6 * H * W  # measured 573 of 768
    holed = sens.clone()
    holed[0, 10, 10] = 0.0
    lost = ok.view(H, W) & ~point_to_plane.surfaces(holed, INTR, SensorOptions()).has_normal[0].view(H, W)
    # the hole and its four neighbours, whose central differences need it
    assert lost.nonzero().tolist() == [[9, 10], [10, 9], [10, 10], [10, 11], [11, 10]]
    # a normal where the stencil lies on one plane, none where it straddles two (a crease)
    plane = torch.zeros(H * W, dtype=torch.long)
    for k, (nrm, off) in enumerate(PLANES, start=1):
        plane[((X.T @ torch.tensor(nrm, dtype=torch.float64)) - off).abs() < 1e-9] = k
    plane = plane.view(H, W)
    c = plane[1:-1, 1:-1]
    one = ((plane[1:-1, 2:] == c) & (plane[1:-1, :-2] == c) & (plane[2:, 1:-1] == c)
           & (plane[:-2, 1:-1] == c))
    inner = ok.view(H, W)[1:-1, 1:-1]
    assert int((~one).sum()) > 60  # measured 89 stencils on a crease
    # measured 2, both with a normal where the crease bends the stencil less than the noise
    # (the floor pixel above is one)
    assert int((inner != one).sum()) <= 3 and not (~inner & one).any()


@pytest.mark.parametrize("nk", [0, 1])
def test_chunked_system_is_the_whole(nk, monkeypatch):
    """The BA linearises the term in chunks of edges (memory of a global BA) and adds each into
    the system in place: one edge a chunk gives the system of all at once, to rounding, focal
    border included."""
    from lgu_recon.ops import ba

    poses, sens, _ = two_views()
    poses[1] = se3.retr(torch.tensor([0.01, 0, 0, 0, 0.01, 0], dtype=torch.float64), poses[1])
    ii, jj = torch.tensor([0, 1, 0, 1]), torch.tensor([1, 0, 1, 0])
    opts = BAOptions(depth_weight=3.0)
    surf = point_to_plane.surfaces(sens, INTR, SensorOptions(), torch.tensor([0, 1]))

    def system():
        S = torch.zeros(6 + nk, 6 + nk, dtype=torch.float64)
        v = torch.zeros(6 + nk, dtype=torch.float64)
        ba._add_depth_system(S, v, poses, surf, INTR, ii, jj, 1, 1, opts, nk)
        return S, v

    whole = system()
    monkeypatch.setattr(ba, "_DEPTH_CHUNK_PAIRS", 1)
    chunked = system()
    assert torch.count_nonzero(whole[0][:6, :6]) > 0
    if nk:
        assert torch.count_nonzero(whole[0][6:, :6]) > 0 and float(whole[0][6, 6]) > 0
        torch.testing.assert_close(whole[0][6:, :6], whole[0][:6, 6:].T, rtol=0, atol=0)
    for a, b in zip(whole, chunked):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=0)


@pytest.mark.parametrize("free", ["focal", "fxfy"])
@pytest.mark.parametrize("reference", [False, True])
def test_depth_alone_finds_the_focal(free, reference, monkeypatch):
    """With no flow weight, the two views' sensor depth back-projected through a focal 3 % off
    (fx and fy 3 % and 2 % off with ``fxfy``) are two differently bent corners: the calibrating
    BA brings the focal and the second pose back, quadratically (the focal blocks are right:
    undamped, so that the damping's linear rate does not hide them), in the compiled BA and in
    the torch reference."""
    if reference:
        monkeypatch.setenv("LGU_RECON_EXT", "0")
    poses, sens, start, ii, jj, targets, weights = depth_only([0.01, -0.01, 0.01, 0.01, -0.01, 0.01])
    intr = INTR.clone()
    intr[:2] *= torch.tensor([1.03, 1.03 if free == "focal" else 1.02], dtype=torch.float64)
    opts = BAOptions(iters=1, depth_weight=1.0, lm=1e-9, ep=1e-9)
    p, d, k = start, sens.clone(), intr
    errors = []
    for _ in range(4):
        p, d, k, _ = calibrating_ba(p, d, k, targets, weights, 1e-4, ii, jj, 1, 2, opts,
                                    disps_sens=sens, free=free)
        errors.append(float((k[:2] / INTR[:2] - 1).abs().max()))
    # measured 2.9e-3, 8.5e-6, 5.0e-11, 1.3e-15 (focal; fxfy alike): the error squares each step
    assert errors[1] < errors[0] / 100 and errors[2] < errors[1] / 1e4 and errors[3] < 1e-13, errors
    assert float(se3.log(se3.compose(p[1], se3.inv(poses[1]))).norm()) < 1e-13  # measured 5e-16
    no_depth = calibrating_ba(start, sens, intr, targets, weights, 1e-4, ii, jj, 1, 2,
                              BAOptions(iters=4), disps_sens=sens, free=free)[2]
    assert torch.equal(no_depth, intr)  # without the term nothing observes the focal
