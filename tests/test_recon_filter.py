"""Multi-view depth filter on known configurations."""

import torch

from lgu_recon.geometry import se3
from lgu_recon.ops.depth_filter import (
    DROID_OFFSETS,
    SYMMETRIC_OFFSETS,
    consistency_mask,
    depth_filter,
    neighbour_edges,
)

H, W = 40, 60
F_PX = 50.0
INTR = torch.tensor([F_PX, F_PX, (W - 1) / 2, (H - 1) / 2], dtype=torch.float64)
Z = 2.0
BASELINE = 0.4  # camera 1 sits 0.4 m right of camera 0: the wall shifts by f b / Z = 10 px


def _two_views():
    """Two cameras facing a wall at z = 2, camera 1 translated by +x; world-to-camera poses."""
    c2w = se3.identity((2,), dtype=torch.float64)
    c2w[1, 0] = BASELINE
    disps = torch.full((2, H, W), 1 / Z, dtype=torch.float64)
    return se3.inv(c2w), disps


def test_neighbour_edges():
    ii, jj = neighbour_edges(5, SYMMETRIC_OFFSETS)
    pairs = set(zip(ii.tolist(), jj.tolist()))
    assert (0, 1) in pairs and (0, 3) in pairs and (0, 4) not in pairs and (4, 1) in pairs
    assert all(0 <= j < 5 and i != j and abs(i - j) <= 3 for i, j in pairs)
    ii, jj = neighbour_edges(8, DROID_OFFSETS)
    assert sorted((jj[ii == 3] - 3).tolist()) == [-3, -2, -1, 3, 4]


def test_two_views_agree_where_they_overlap():
    w2c, disps = _two_views()
    counts = depth_filter(w2c, disps, INTR, (-1, 1), thresh=0.01)
    shift = int(F_PX * BASELINE / Z)  # 10 px
    # camera 0's pixel x lands at x - 10 in camera 1: visible for x >= 10
    assert (counts[0, :, shift:] == 1).all() and (counts[0, :, :shift] == 0).all()
    # camera 1's pixel x lands at x + 10 in camera 0
    assert (counts[1, :, :W - shift] == 1).all() and (counts[1, :, W - shift:] == 0).all()


def test_threshold_is_relative_depth():
    w2c, disps = _two_views()
    disps[1] = 1 / (Z * 1.03)  # camera 1 sees the wall 3 % farther
    assert depth_filter(w2c, disps, INTR, (-1, 1), thresh=0.02).sum() == 0
    counts = depth_filter(w2c, disps, INTR, (-1, 1), thresh=0.04)
    assert counts[0, :, 12:-12].min() == 1 and counts[1, :, 12:-12].min() == 1
    # the same in another unit: scaling the world keeps the counts
    scaled = w2c.clone()
    scaled[:, :3] *= 7.0
    rescaled = depth_filter(scaled, disps / 7.0, INTR, (-1, 1), thresh=0.04)
    torch.testing.assert_close(rescaled, counts)


def test_invalid_pixels_do_not_count():
    w2c, disps = _two_views()
    disps[1, :, 30:] = 0
    counts = depth_filter(w2c, disps, INTR, (-1, 1), thresh=0.01)
    assert (counts[1, :, 30:] == 0).all()  # no depth, no vote
    assert (counts[0, :, 40:] == 0).all()  # lands on camera 1's hole (x - 10 >= 30)
    assert (counts[0, :, 10:40] == 1).all()


def test_droid_neighbours_skip_the_next_keyframes():
    w2c, disps = _two_views()
    counts = depth_filter(w2c, disps, INTR, DROID_OFFSETS, thresh=0.01)
    assert counts[0].sum() == 0  # keyframe 0 only looks at +3, +4, +5
    assert (counts[1, :, :W - 10] == 1).all()  # keyframe 1 looks at -1


def test_consistency_mask():
    disps = torch.full((1, 4, 4), 1.0)
    disps[0, 0, 0] = 0.2  # far pixel: below half the mean inverse depth
    disps[0, 0, 1] = 0.0
    counts = torch.full((1, 4, 4), 2, dtype=torch.int32)
    counts[0, 3, 3] = 1
    keep = consistency_mask(disps, counts, min_count=2, mean_frac=0.5)
    assert not keep[0, 0, 0] and not keep[0, 0, 1] and not keep[0, 3, 3]
    assert keep.sum() == 13
