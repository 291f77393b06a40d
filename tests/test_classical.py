"""The weight-free matcher against ground-truth flow of the synthetic room, at full and reduced
flow resolution, and its motion-filter value."""

import numpy as np
import pytest
import torch

from lgu_recon import synthetic
from lgu_recon.config.options import ClassicalOptions
from lgu_recon.matchers.classical import ClassicalMatcher
from lgu_recon.slam.buffer import KeyframeBuffer

SIZE = (240, 320)


@pytest.fixture(scope="module")
def seq():
    return synthetic.render_sequence(4, size=SIZE, seed=1)


def _grid_flow_error(seq, options):
    """Mean error (grid px) of the targets of edge 0 -> 2 (started at zero motion) against the
    ground-truth flow at the grid cell centres, over cells with confidence; and the motion value."""
    matcher = ClassicalMatcher(options)
    buf = KeyframeBuffer(4, SIZE, torch.as_tensor(seq.intrinsics, dtype=torch.float32), matcher.grid)
    feats = []
    for k in (0, 2):
        img = torch.from_numpy(seq.images[k]).permute(2, 0, 1).contiguous()
        feats.append(matcher.features(img))
        buf.append(k, float(k), img, feats[-1])
    ii, jj = torch.tensor([0]), torch.tensor([1])
    out = matcher.match(buf, ii, jj, buf.reproject(ii, jj).coords)
    c2w = seq.c2w_matrices()
    flow, valid = synthetic.ground_truth_flow(seq.depths[0], seq.depths[2], c2w[0], c2w[2], seq.intrinsics)
    cy, cx = np.mgrid[3:SIZE[0]:8, 3:SIZE[1]:8]  # the pixel nearest each cell centre (8k + 3.5)
    gt = (np.stack([cx, cy], -1) + 0.5 + flow[cy, cx] - 3.5) / 8.0
    w = out.weights[0, ..., 0].numpy()
    keep = valid[cy, cx] & (w > 0.1)
    err = np.linalg.norm(out.targets[0].numpy() - gt, axis=-1)[keep]
    return float(err.mean()), matcher.motion(feats[0], feats[1]), float(keep.mean())


def test_targets_match_ground_truth_flow_at_full_and_half_resolution(seq):
    full, motion_full, kept_full = _grid_flow_error(seq, ClassicalOptions())
    half, motion_half, kept_half = _grid_flow_error(seq, ClassicalOptions(scale=0.5))
    assert kept_full > 0.5 and kept_half > 0.5
    assert full < 0.1  # grid px: under a working pixel
    assert half < 0.15
    assert motion_half == pytest.approx(motion_full, rel=0.1)
    assert motion_full > 1.0  # two frames of the walk move the image by grid pixels


def test_scale_must_divide_the_grid():
    with pytest.raises(ValueError, match="scale"):
        ClassicalOptions(scale=0.3)
