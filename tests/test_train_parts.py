"""Pieces of training: losses, frame graph, data sources, augmentation, gradients through the loop."""

import math

import numpy as np
import pytest
import torch

from lgu_recon import synthetic
from lgu_recon.errors import InputError
from lgu_recon.geometry import se3
from lgu_recon.geometry.grid import NETWORK
from lgu_recon.model.network import build_network
from lgu_recon.config.model import NetworkOptions
from lgu_recon.train import data as D
from lgu_recon.config.train import GraphOptions, LossWeights
from lgu_recon.train.losses import Truth, discounts, geodesic_error, self_supervised, training_loss
from lgu_recon.train.trainer import set_trainable
from lgu_recon.train.unroll import frame_graph, initial_estimate, unroll

SIZE = (64, 96)


@pytest.fixture(scope="module")
def clip():
    src = D.SyntheticSource(SIZE, [3])
    return D.normalize_scale(src.load(0, [0, 3, 6, 9]))


def test_discounts_weight_the_last_iteration_fully():
    assert discounts(3, 0.9) == pytest.approx([0.81, 0.9, 1.0])


def test_geodesic_error_is_the_relative_pose_error():
    g = torch.Generator().manual_seed(0)
    gt = se3.exp(0.3 * torch.randn(4, 6, generator=g, dtype=torch.float64))
    ii, jj = torch.tensor([0, 1, 2]), torch.tensor([1, 2, 3])
    tau, phi = geodesic_error(gt, gt, ii, jj)
    # measured 1.2e-16 and 1.1e-17, float rounding
    assert float(tau.max()) < 1e-12 and float(phi.max()) < 1e-12
    # a common world transform leaves relative poses unchanged; a rotated frame 3 does not
    W = se3.exp(torch.tensor([0.5, -1.0, 2.0, 0.1, 0.2, -0.3], dtype=torch.float64))
    moved = se3.compose(gt, W.expand(4, 7))
    # measured 6.6e-16, float rounding
    assert float(sum(x.max() for x in geodesic_error(moved, gt, ii, jj))) < 1e-12
    bent = gt.clone()
    bent[3] = se3.retr(torch.tensor([0, 0, 0, 0.0, 0.1, 0], dtype=torch.float64), gt[3])
    tau, phi = geodesic_error(bent, gt, ii, jj)
    # measured 1.2e-16 off and 1.1e-17, float rounding
    assert phi[2] == pytest.approx(0.1, abs=1e-12) and float(phi[:2].max()) < 1e-12


def test_self_supervised_loss_forms():
    g = torch.Generator().manual_seed(1)
    mean = (torch.rand(2, 3, 4, 2, generator=g, dtype=torch.float64) * 5).requires_grad_(True)
    cov = 0.05 + torch.rand(2, 3, 4, 2, generator=g, dtype=torch.float64) * 5
    coords = (mean.detach() + torch.randn(mean.shape, generator=g, dtype=torch.float64)).requires_grad_(True)
    valid = torch.ones(2, 3, 4, dtype=torch.float64)
    det = cov[..., 0] * cov[..., 1]
    mean_, coords_ = mean.detach(), coords.detach()
    expect = (((mean_ - coords_) ** 2).sum(-1) / (2 * det) + 0.5 * det.log()).mean()
    paper = self_supervised(mean, cov, coords, valid, "paper")
    assert float(paper.detach()) == pytest.approx(float(expect), rel=1e-12)
    paper.backward()
    assert coords.grad is None and mean.grad is not None  # the reprojection is only the target
    theta = 2 * det
    expect_up = ((coords_.norm(dim=-1) - mean_.norm(dim=-1)).abs() / (2 * theta) + theta.sqrt().log()).mean()
    up = self_supervised(mean, cov, coords, valid, "upstream")
    assert float(up.detach()) == pytest.approx(float(expect_up), rel=1e-12)
    up.backward()
    assert coords.grad is not None
    # invalid pixels do not count in the paper form
    valid[0] = 0
    part = self_supervised(mean, cov, coords, valid, "paper")
    expect = (((mean_ - coords_) ** 2).sum(-1) / (2 * det) + 0.5 * det.log())[1].mean()
    assert float(part.detach()) == pytest.approx(float(expect), rel=1e-12)
    with pytest.raises(ValueError, match="self-supervised"):
        LossWeights(self_form="kendall")


def test_frame_graph_radius_and_flow_edges(clip):
    K = NETWORK.intrinsics(clip.intrinsics)
    disps = NETWORK.pick(clip.disps)
    ii, jj = frame_graph(clip.poses, disps, K, GraphOptions(radius=1), use_flow=False)
    assert sorted(zip(ii.tolist(), jj.tolist())) == [(0, 1), (1, 0), (1, 2), (2, 1), (2, 3), (3, 2)]
    ii, jj = frame_graph(clip.poses, disps, K, GraphOptions(radius=1, flow_thresh=1e6, max_edges=24))
    assert len(ii) == 12  # every ordered pair
    ii, jj = frame_graph(clip.poses, disps, K, GraphOptions(radius=1, flow_thresh=1e6, max_edges=8))
    assert len(ii) == 8 and {(0, 1), (3, 2)} <= set(zip(ii.tolist(), jj.tolist()))
    ii, jj = frame_graph(clip.poses, disps, K, GraphOptions(radius=1, flow_thresh=0.0))
    assert len(ii) == 6


def test_normalize_scale_keeps_the_flow(clip):
    # measured 1.2e-7 off (one float32 ulp) and 7.6e-8 relative: float32 rounding
    assert float(clip.disps[clip.disps > D.MIN_DISP].mean()) == pytest.approx(1.0, rel=1e-6)
    raw = D.SyntheticSource(SIZE, [3]).load(0, [0, 3, 6, 9])
    assert torch.allclose(D.clip_flow(raw), D.clip_flow(clip), rtol=1e-6, atol=0)
    assert float(D.clip_flow(clip).min()) > 1.0


def test_augment_identity_and_intrinsics():
    src = D.SyntheticSource(SIZE, [4])
    clip = src.load(0, [0, 1])
    rng = np.random.default_rng(0)
    same = D.augment(clip, D.AugmentOptions(size=SIZE, jitter=0, hue=0, grayscale_prob=0,
                                            log2_scale=(0, 0)), rng)
    assert torch.equal(same.images, clip.images) and torch.equal(same.disps, clip.disps)
    assert torch.allclose(same.intrinsics, clip.intrinsics, rtol=1e-6, atol=0)  # measured 0
    # twice the size: the intrinsics of a camera rendering at twice the size
    big = D.augment(clip, D.AugmentOptions(size=(128, 192), jitter=0, hue=0, grayscale_prob=0,
                                           log2_scale=(0, 0)), rng)
    assert big.images.shape[-2:] == (128, 192)
    # measured 4.1e-8 relative, float32 rounding
    assert np.allclose(big.intrinsics.numpy(), synthetic.intrinsics_for((128, 192)), rtol=1e-6,
                       atol=0)
    # zoom 2x and centre crop: focal doubles, the principal point stays at the centre
    zoom = D.augment(clip, D.AugmentOptions(size=SIZE, jitter=0, hue=0, grayscale_prob=0,
                                            log2_scale=(1, 1)), rng)
    f0, _, cx0, cy0 = clip.intrinsics.tolist()
    # measured 0, float32 rounding
    assert zoom.intrinsics.tolist() == pytest.approx([2 * f0, 2 * f0, cx0, cy0], rel=1e-6)
    gray = D.augment(clip, D.AugmentOptions(size=SIZE, grayscale_prob=1.0), rng)
    assert torch.equal(gray.images[:, 0], gray.images[:, 1])
    with pytest.raises(ValueError, match="multiples of 8"):
        D.AugmentOptions(size=(60, 96))


def test_color_jitter_factors():
    x = torch.rand(2, 3, 8, 8, generator=torch.Generator().manual_seed(0)) * 200 + 20
    # float32 rounding, measured relative: 1.9e-7, 5.4e-7 and 1.6e-7 (at most 5.7e-7, 1.05e-6
    # and 4.3e-7 over seeds 0 to 199)
    assert torch.allclose(D.color_jitter(x, 1, 1, 1, 0, False), x, rtol=1e-6, atol=0)
    assert torch.allclose(D.color_jitter(x, 1, 1, 1, 1.0, False), x, rtol=2e-6, atol=0)  # a full turn
    assert torch.allclose(D.color_jitter(x, 1.1, 1, 1, 0, False), (x * 1.1).clamp(0, 255), rtol=1e-6,
                          atol=0)
    assert not torch.allclose(D.color_jitter(x, 1, 1, 1, 0.2, False), x, atol=1.0)


def test_tartanair_layout(tmp_path):
    import cv2

    d = tmp_path / "abandonedfactory" / "Easy" / "P000"
    (d / "image_left").mkdir(parents=True)
    (d / "depth_left").mkdir()
    rows = []
    for k in range(5):
        cv2.imwrite(str(d / "image_left" / f"{k:06d}_left.png"), np.full((48, 64, 3), 10 * k, np.uint8))
        np.save(d / "depth_left" / f"{k:06d}_left_depth.npy", np.full((48, 64), 10.0, np.float32))
        rows.append([5.0 * k, 0, 0, 0, 0, 0, 1])  # NED: moving north = forward
    np.savetxt(d / "pose_left.txt", np.array(rows))
    src = D.open_source(tmp_path)
    assert isinstance(src, D.TartanAirSource) and src.lengths() == [5]
    clip = src.load(0, [0, 2])
    assert clip.images.shape == (2, 3, 48, 64)
    # 10 m / 5 -> 2; measured 0, float32 rounding
    assert torch.allclose(clip.disps, torch.full_like(clip.disps, 0.5), rtol=0, atol=1e-6)
    # world-to-camera of a camera 2 units forward (z) of the origin
    # measured 0, float32 rounding
    assert torch.allclose(clip.poses[1], torch.tensor([0, 0, -2.0, 0, 0, 0, 1]), rtol=0, atol=1e-6)
    assert clip.intrinsics.tolist() == list(D.TARTAN_INTRINSICS)
    np.savetxt(d / "pose_left.txt", np.array(rows[:4]))
    with pytest.raises(InputError, match="must match"):
        D.TartanAirSource(tmp_path).lengths()


def test_tum_source_reads_synthetic_folder(tmp_path):
    seq = synthetic.render_sequence(6, size=SIZE, seed=2)
    synthetic.write_tum_folder(seq, tmp_path / "seq")
    src = D.open_source(tmp_path)
    assert isinstance(src, D.TUMSource) and src.lengths() == [6]
    clip = src.load(0, [1, 4])
    w2c = se3.inv(torch.as_tensor(seq.poses_c2w[[1, 4]])).float()
    assert torch.allclose(clip.poses, w2c, rtol=1e-6, atol=1e-7)  # measured 2.3e-7 rel, 3.7e-9 abs
    depth = torch.as_tensor(seq.depths[[1, 4]])
    # measured 3.1e-5 relative: the depth PNG's quantisation
    assert torch.allclose(clip.disps, 1 / depth, rtol=4.6e-5)
    (tmp_path / "seq" / "calib.txt").unlink()
    with pytest.raises(InputError, match="calib.txt"):
        D.open_source(tmp_path / "seq")
    with pytest.raises(InputError, match="no such data folder"):
        D.open_source(tmp_path / "missing")


def test_sample_clip_respects_the_flow_band():
    src = D.SyntheticSource(SIZE, [5, 6])
    rng = np.random.default_rng(3)
    for _ in range(3):
        clip = D.sample_clip(src, 3, rng, fmin=3.0, fmax=12.0)
        flow = D.clip_flow(clip)
        assert bool(((flow >= 3.0) & (flow <= 12.0)).all()), flow


@pytest.mark.parametrize("trainable", ["lgu", "all"])
def test_gradients_reach_the_trainable_modules(clip, trainable):
    torch.manual_seed(0)
    net = build_network(NetworkOptions(variant="lgu"))
    params = set_trainable(net, trainable)
    names = {n for n, p in net.named_parameters() if p.requires_grad}
    assert ("fnet.conv1.weight" in names) == (trainable == "all")
    assert {"GA.covMap.weight", "ofsMap.weight", "update.gru.kanz_glo.spline_weight"} <= names
    K = NETWORK.intrinsics(clip.intrinsics)
    ii, jj = frame_graph(clip.poses, NETWORK.pick(clip.disps), K, GraphOptions(), use_flow=False)
    poses, disps = initial_estimate(clip.poses, (8, 12))
    assert torch.equal(poses[:2], clip.poses[:2]) and torch.equal(poses[3], clip.poses[1])
    result = unroll(net, clip.images, clip.intrinsics, poses, disps, ii, jj, iters=2)
    assert len(result.iterations) == 2 and result.gaussian is not None
    assert torch.equal(result.iterations[-1].poses[:2], clip.poses[:2])  # the gauge is held
    assert result.iterations[-1].disps_up.shape == clip.disps.shape
    loss, metrics = training_loss(result, Truth(clip.poses, clip.disps, clip.intrinsics))
    assert math.isfinite(float(loss.detach())) and metrics["epe"] > 0
    loss.backward()
    grads = {n: p.grad for n, p in net.named_parameters()}
    for n in ("GA.covMap.weight", "GA.meanMap.weight", "ofsMap.weight", "update.delta.2.weight"):
        if n in names:
            assert grads[n] is not None and float(grads[n].abs().sum()) > 0, n
    assert all(grads[n] is None for n, p in net.named_parameters() if not p.requires_grad)
    assert len(params) == len(names)


def test_autocast_path_keeps_ba_in_float32(clip):
    """The AMP path (autocast for the network; float16 on CUDA) through the CPU's autocast, in
    bfloat16 (CPU float16 backward is very slow): loss within 0.013 % (measured 0.0092 %, the
    same at 1 and 2 threads), poses and depths stay float32, gradients finite."""
    torch.manual_seed(0)
    net = build_network(NetworkOptions(variant="lgu"))
    K = NETWORK.intrinsics(clip.intrinsics)
    ii, jj = frame_graph(clip.poses, NETWORK.pick(clip.disps), K, GraphOptions(), use_flow=False)
    poses, disps = initial_estimate(clip.poses, (8, 12))
    truth = Truth(clip.poses, clip.disps, clip.intrinsics)
    losses = []
    for dtype in (None, torch.bfloat16):
        net.zero_grad()
        result = unroll(net, clip.images, clip.intrinsics, poses, disps, ii, jj, iters=2,
                        autocast=dtype)
        assert result.iterations[-1].poses.dtype == result.iterations[-1].disps.dtype == torch.float32
        loss, _ = training_loss(result, truth)
        loss.backward()
        assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
        losses.append(float(loss.detach()))
    assert losses[1] == pytest.approx(losses[0], rel=1.3e-4)  # measured 9.2e-5
