"""The weight-free matcher against ground-truth flow of the synthetic room, at full and reduced
flow resolution, its motion-filter value, and its confidence where a match cannot be trusted
(occlusion, no texture) or must still be trusted (a change of exposure)."""

import cv2
import numpy as np
import pytest
import torch

from lgu_recon import synthetic
from lgu_recon.config.options import REMEASURE_AUTO, SCALE_AUTO_MIN_PX, ClassicalOptions
from lgu_recon.matchers.classical import ClassicalMatcher, texture_of
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.motion_filter import MotionFilter

SIZE = (240, 320)


@pytest.fixture(scope="module")
def seq():
    return synthetic.render_sequence(4, size=SIZE, seed=1)


@pytest.fixture(scope="module")
def truth(seq):
    """Ground-truth targets ``(h, w, 2)`` (grid px) of the cells of frame 0 in frame 2, and
    which cells have them ``(h, w)``."""
    c2w = seq.c2w_matrices()
    flow, valid = synthetic.ground_truth_flow(seq.depths[0], seq.depths[2], c2w[0], c2w[2], seq.intrinsics)
    cy, cx = np.mgrid[3:SIZE[0]:8, 3:SIZE[1]:8]  # the pixel nearest each cell centre (8k + 3.5)
    return (np.stack([cx, cy], -1) + 0.5 + flow[cy, cx] - 3.5) / 8.0, valid[cy, cx]


def _match(seq, image_i, image_j, options=ClassicalOptions(remeasure=1.0, scale=1.0)):
    """Targets ``(h, w, 2)`` and confidence ``(h, w)`` of the edge ``i -> j`` started at zero
    motion, and the matcher's motion value."""
    matcher = ClassicalMatcher(options)
    buf = KeyframeBuffer(4, SIZE, torch.as_tensor(seq.intrinsics, dtype=torch.float32), matcher.grid)
    feats = []
    for k, image in enumerate((image_i, image_j)):
        img = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous()
        feats.append(matcher.features(img))
        buf.append(k, float(k), feats[-1])
    ii, jj = torch.tensor([0]), torch.tensor([1])
    out = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
    return out.targets[0].numpy(), out.weights[0, ..., 0].numpy(), matcher.motion(*feats)[0]


def _error(truth, targets, weights):
    """Mean target error (grid px) over the cells with confidence, and the fraction kept."""
    gt, valid = truth
    keep = valid & (weights > 0.1)
    return float(np.linalg.norm(targets - gt, axis=-1)[keep].mean()), float(keep.mean())


def test_targets_match_ground_truth_flow_at_full_and_half_resolution(seq, truth):
    t_full, w_full, motion_full = _match(seq, seq.images[0], seq.images[2])
    t_half, w_half, motion_half = _match(seq, seq.images[0], seq.images[2], ClassicalOptions(scale=0.5, remeasure=1.0))
    full, kept_full = _error(truth, t_full, w_full)
    half, kept_half = _error(truth, t_half, w_half)
    assert kept_full > 0.57 and kept_half > 0.57  # measured 0.86, 0.855
    assert full < 0.069  # grid px; measured 0.046
    assert half < 0.138  # measured 0.092
    assert motion_half == pytest.approx(motion_full, rel=0.1)
    assert motion_full > 1.0  # two frames of the walk move the image by grid pixels


@pytest.mark.parametrize("gain", [0.6, 1.4])
def test_a_change_of_exposure_keeps_confidence_and_accuracy(seq, truth, gain):
    """Auto-exposure: frame 2 darker or brighter as a whole.  Without the gain fit the
    confidence fell to 0.12-0.14 and the error tripled (0.16 grid px)."""
    exposed = np.clip(seq.images[2].astype(np.float32) * gain, 0, 255).astype(np.uint8)
    targets, weights, _ = _match(seq, seq.images[0], exposed)
    err, _ = _error(truth, targets, weights)
    assert err < 0.077  # measured 0.046 (gain 0.6), 0.051 (gain 1.4)
    assert weights[truth[1]].mean() > 0.54  # measured 0.84, 0.81 (0.84 at the true exposure)


def test_no_confidence_without_texture(seq):
    blank = seq.images[0].copy()
    blank[64:128, 96:192] = 128  # grid cells rows 8-15, columns 12-23
    _, weights, _ = _match(seq, blank, seq.images[2])
    inside = np.zeros(weights.shape, bool)
    inside[9:15, 13:23] = True  # a cell away from the block's border
    assert weights[inside].max() < 1e-3  # measured 0.0: the texture check
    assert weights[~inside].mean() > 0.48  # measured 0.72


def test_occluded_cells_lose_confidence(seq, truth):
    """A textured square pasted into frame 2 only hides what frame 0's cells would match."""
    rng = np.random.default_rng(5)
    square = cv2.resize(rng.integers(0, 255, (12, 12, 3), dtype=np.uint8), (80, 80),
                        interpolation=cv2.INTER_NEAREST)
    occluded_image = seq.images[2].copy()
    occluded_image[80:160, 120:200] = square
    _, weights, _ = _match(seq, seq.images[0], occluded_image)
    x, y = truth[0][..., 0] * 8 + 3.5, truth[0][..., 1] * 8 + 3.5  # true targets, pixels
    hidden = (x > 128) & (x < 192) & (y > 88) & (y < 152)  # a cell inside the square's border
    assert hidden.sum() >= 40  # measured 64 cells
    assert weights[hidden].mean() < 0.18  # measured 0.12
    assert weights[~hidden].mean() > 0.49  # measured 0.73


def test_both_directions_on_two_threads_measure_what_one_thread_does(seq):
    """The two directions of a pair run side by side when torch may use two threads: the same
    targets and confidences, bit for bit, as one after the other."""
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _match(seq, seq.images[0], seq.images[2])
        torch.set_num_threads(2)
        two = _match(seq, seq.images[0], seq.images[2])
    finally:
        torch.set_num_threads(threads)
    assert np.array_equal(one[0], two[0]) and np.array_equal(one[1], two[1])
    assert (one[1] > 0.1).mean() > 0.5  # a real measurement: most cells confident


def _features(matcher, image):
    return matcher.features(torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).contiguous())


@pytest.fixture(scope="module")
def slowing():
    """Frames 55-71 of the room's walk (seed 0), where the image moves 0.1-0.7 grid px a frame,
    each with the true texture-weighted mean flow (grid px) from frame 55 (the motion filter's
    value with exact flow), and the first frame of another room (seed 3) seen from the same
    camera."""
    scene, c2w = synthetic.make_scene(0), synthetic.camera_path(72, "walk", 0)
    K = synthetic.intrinsics_for(SIZE, 60.0)
    frames = {k: synthetic.render(scene, c2w[k], K, SIZE, 2) for k in range(55, 72)}
    other = synthetic.render(synthetic.make_scene(3), synthetic.camera_path(1, "walk", 3)[0], K, SIZE, 2)[0]
    matcher = ClassicalMatcher(ClassicalOptions(remeasure=1.0, scale=1.0))
    feats = {k: _features(matcher, f[0]) for k, f in frames.items()}
    texture = texture_of(feats[55])
    truth = {}
    for k in range(56, 72):
        flow, valid = synthetic.ground_truth_flow(frames[55][1], frames[k][1], c2w[55], c2w[k], K)
        w = texture * valid
        truth[k] = float((np.linalg.norm(flow, axis=-1) * w).sum() / w.sum()) / 8
    return matcher, feats, truth, {k: f[0] for k, f in frames.items()}, other


def test_seeded_motion_follows_the_true_flow_where_dis_alone_loses_it(slowing):
    """Each frame's flow from the reference seeded with the previous frame's follows the true
    motion (measured: within 1.9 %, 0.69-4.73 grid px); DIS alone from the reference stops
    growing once the displacement outgrows its pyramid (measured 1.58 grid px at frame 65 for a
    true 2.99), which kept the walk's first loop free of keyframes."""
    matcher, feats, truth, _, _ = slowing
    state = None
    for k in range(56, 72):
        seeded, state = matcher.motion(feats[55], feats[k], state)
        assert seeded == pytest.approx(truth[k], rel=0.03), k
    alone, _ = matcher.motion(feats[55], feats[65])
    assert alone < 0.75 * truth[65]  # what the seed is for


def test_motion_filter_accepts_the_first_frame_past_its_threshold(slowing):
    """Fed frames 56-71 one by one, a 2.4 grid px filter accepts frame 61 (true motion 2.47 from
    frame 55, 2.30 at frame 60), then measures from frame 61 with a fresh seed."""
    matcher, feats, truth, _, _ = slowing
    motion = MotionFilter(matcher, 2.4)
    assert motion(feats[55]) == "moved"
    accepted = [k for k in range(56, 72) if motion(feats[k])]
    assert truth[60] < 2.4 < truth[61]
    assert accepted[0] == 61
    assert motion._last is feats[accepted[-1]]  # later frames are measured from the last accepted


def test_a_cut_is_a_candidate_the_flow_lost_track_of(slowing):
    """After frames 56-60 the seed carries the walk's flow; another room next explains 0.36 of
    the reference's texture (measured; frame 56: 0.97): however small the flow DIS adds, the
    frame is a candidate, and one the flow lost track of (``unfollowed``).  Frames with nothing
    to judge are not: a black one (motion 0.06 measured), one at 0.6 of the exposure (2.25
    against frame 60's 2.28 seeded)."""
    matcher, feats, _, images, other = slowing
    motion = MotionFilter(matcher, 2.4)
    motion(feats[55])
    assert [motion(feats[k]) for k in range(56, 61)] == [None] * 5
    assert motion(_features(matcher, other)) == "unfollowed"
    assert matcher.motion(feats[55], _features(matcher, other))[0] == float("inf")  # unseeded too
    black = matcher.motion(feats[55], _features(matcher, np.zeros_like(images[60])))[0]
    dark = matcher.motion(feats[55], _features(matcher, (images[60] * 0.6).astype(np.uint8)))[0]
    assert black < 0.09 and 1.5 < dark < 2.4
    off = ClassicalMatcher(ClassicalOptions(remeasure=1.0, scale=1.0, follow_min=0.0))
    assert off.motion(feats[55], _features(off, other))[0] < 2.2  # measured 1.45: what the check is for


def test_scale_must_divide_the_grid():
    with pytest.raises(ValueError, match="scale"):
        ClassicalOptions(scale=0.3)


def test_auto_options_are_settled_by_the_kind_and_size_of_input():
    """``auto`` re-measures monocular video after 2 grid px of drift, RGB-D video and photos
    after 1; it takes video's flow at half resolution where that keeps SCALE_AUTO_MIN_PX pixels,
    photos' always at full; a number stays as given; the matcher refuses options that are not
    settled, and a bad value names the key."""
    auto = ClassicalOptions()
    assert auto.remeasure == "auto" and auto.scale == "auto"
    small, large = (240, 320), (384, 512)
    assert (240 // 2) * (320 // 2) < SCALE_AUTO_MIN_PX <= (384 // 2) * (512 // 2)
    assert auto.for_input("video", False, small).remeasure == REMEASURE_AUTO["mono video"] == 2.0
    assert auto.for_input("video", True, small).remeasure == REMEASURE_AUTO["rgbd video"] == 1.0
    for depth in (False, True):
        assert auto.for_input("photos", depth, small).remeasure == REMEASURE_AUTO["photos"] == 1.0
        assert auto.for_input("video", depth, small).scale == 1.0
        assert auto.for_input("video", depth, large).scale == 0.5
        assert auto.for_input("photos", depth, large).scale == 1.0
    assert auto.for_input("video", False, (240, 800)).scale == 0.5  # KITTI's 800x240: 48000 px at half
    given = ClassicalOptions(remeasure=3.0, scale=0.25).for_input("video", False, large)
    assert (given.remeasure, given.scale) == (3.0, 0.25)
    assert auto.for_input("video", False, large).settled and not auto.settled
    with pytest.raises(ValueError, match="settled"):
        ClassicalMatcher(auto)
    with pytest.raises(ValueError, match="settled"):
        ClassicalMatcher(ClassicalOptions(remeasure=1.0))  # the scale is still auto
    for bad in ("sometimes", 0.0):
        with pytest.raises(ValueError, match="remeasure"):
            ClassicalOptions(remeasure=bad)
    with pytest.raises(ValueError, match="scale"):
        ClassicalOptions(scale="often")


def test_measurements_are_reused_until_a_frame_leaves_the_buffer(seq):
    """A pair measured once is not measured again while the estimate stays put; a frame removed
    from the buffer takes its pairs' measurements with it (they are never asked for again), and
    the pairs of the frames left keep theirs."""
    matcher = ClassicalMatcher()
    buf = KeyframeBuffer(4, SIZE, torch.as_tensor(seq.intrinsics, dtype=torch.float32), matcher.grid)
    for k in range(3):
        img = torch.from_numpy(np.ascontiguousarray(seq.images[k])).permute(2, 0, 1).contiguous()
        buf.append(10 + k, float(k), matcher.features(img))
    ii, jj = torch.tensor([0, 1, 0]), torch.tensor([1, 2, 2])
    first = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
    assert set(matcher._cache) == {(10, 11), (11, 10), (11, 12), (12, 11), (10, 12), (12, 10)}
    again = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
    assert torch.equal(first.targets, again.targets)
    buf.remove(1)  # frame 11 leaves; slots 0, 1 are frames 10, 12
    ii, jj = torch.tensor([0]), torch.tensor([1])
    kept = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
    assert set(matcher._cache) == {(10, 12), (12, 10)} and set(matcher._keys_of) == {10, 12}
    assert torch.equal(kept.targets[0], first.targets[2])


def test_pairs_behind_the_horizon_are_forgotten_but_the_global_bas_neighbours(seq):
    """``forget_pairs(before, keep_within)`` drops the measured pairs with a slot before
    ``before`` that lie more than ``keep_within`` slots apart, keeps the near ones and every pair
    inside; a forgotten pair asked for again is measured anew, the same as the first time."""
    matcher = ClassicalMatcher()
    buf = KeyframeBuffer(5, SIZE, torch.as_tensor(seq.intrinsics, dtype=torch.float32), matcher.grid)
    for k in range(4):
        img = torch.from_numpy(np.ascontiguousarray(seq.images[k])).permute(2, 0, 1).contiguous()
        buf.append(10 + k, float(k), matcher.features(img))
    ii, jj = torch.tensor([0, 0, 0, 1, 2]), torch.tensor([1, 2, 3, 3, 3])
    first = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
    assert len(matcher._cache) == 10
    matcher.forget_pairs(buf, before=2, keep_within=1)
    # (10, 12), (10, 13), (11, 13) reach behind slot 2 and are 2-3 slots apart; (12, 13) is inside
    assert set(matcher._cache) == {(10, 11), (11, 10), (12, 13), (13, 12)}
    assert all(key in matcher._cache for f, keys in matcher._keys_of.items() for key in keys)
    measured = []
    measure = matcher._measure
    matcher._measure = lambda *a: measured.append(1) or measure(*a)
    again = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
    assert len(measured) == 3 and len(matcher._cache) == 10
    assert torch.equal(first.targets, again.targets) and torch.equal(first.weights, again.weights)
