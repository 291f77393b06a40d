"""Sparse features where dense flow cannot reach: SIFT matches give the relative pose of a wide
baseline, PnP against the map's depth gives the absolute pose with the map's scale, a new slot's
depth is initialised from the triangulated matches, and the agreement test tells a right pose
from a slightly wrong one.  Truth: the synthetic room's poses and depth."""

import cv2
import numpy as np
import pytest
import torch

from lgu_recon import synthetic
from lgu_recon.geometry import se3
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.matchers import sparse
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.registration import SparseRegistrar
from lgu_recon.slam.system import sensor_disparity

SIZE = (240, 320)
J = 30  # frame 30 of the walk: 2.35 m and 6.8 degrees from frame 0


@pytest.fixture(scope="module")
def seq():
    return synthetic.render_sequence(J + 1, size=SIZE, seed=0)


def _image(rgb: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(rgb).permute(2, 0, 1).contiguous()


def _K(seq):
    fx, fy, cx, cy = seq.intrinsics
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _relative(seq):
    """``x_J = R x_0 + t`` from the true poses."""
    T = seq.c2w_matrices()
    rel = np.linalg.inv(T[J]) @ T[0]
    return rel[:3, :3], rel[:3, 3]


def _angle(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def matched(seq):
    gray = [cv2.cvtColor(seq.images[k], cv2.COLOR_RGB2GRAY) for k in (0, J)]
    a, b = (sparse.detect(g, 2000) for g in gray)
    pairs = sparse.match(a, b, 0.8)
    return a.xy[pairs[:, 0]], b.xy[pairs[:, 1]]


def test_match_is_mutual_nearest_neighbours_passing_the_ratio_test(seq):
    """The matrix-product matcher gives exactly the pairs of OpenCV's brute-force kNN matcher,
    run both ways: mutual nearest neighbours whose nearest is under 0.8 of the second nearest."""
    gray = [cv2.cvtColor(seq.images[k], cv2.COLOR_RGB2GRAY) for k in (0, 10)]
    a, b = (sparse.detect(g, 2000) for g in gray)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    forward = bf.knnMatch(a.desc, b.desc, k=2)
    backward = {m.queryIdx: m.trainIdx for m, in bf.knnMatch(b.desc, a.desc, k=1)}
    want = {(m.queryIdx, m.trainIdx) for m, n in forward
            if m.distance < 0.8 * n.distance and backward[m.trainIdx] == m.queryIdx}
    got = {tuple(p) for p in sparse.match(a, b, 0.8).tolist()}
    assert len(want) > 300  # measured 363 on this pair
    assert got == want


def test_relative_pose_of_a_wide_baseline(seq, matched):
    R_true, t_true = _relative(seq)
    R, t, inliers = sparse.relative_pose(*matched, _K(seq), ransac_px=1.0)
    assert inliers.sum() >= 170  # measured 258 of 276 matches
    assert _angle(R.T @ R_true) < 0.9  # measured 0.60 degrees
    cos = t @ t_true / np.linalg.norm(t_true)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.7  # measured 1.79 degrees


def test_no_relative_pose_from_matches_that_do_not_move(seq, matched):
    """A camera that stood still gives matches on the same pixels: no epipolar geometry, and
    OpenCV's five-point solver raises on it; the answer is "cannot be estimated"."""
    xa = matched[0]
    assert sparse.relative_pose(xa, xa.copy(), _K(seq), ransac_px=1.0) is None


def test_agreement_tells_a_right_pose_from_one_two_degrees_off(seq, matched):
    R_true, t_true = _relative(seq)
    _, _, inliers = sparse.relative_pose(*matched, _K(seq), ransac_px=1.0)
    xa, xb = matched[0][inliers], matched[1][inliers]
    right = sparse.sampson_agreement(R_true, t_true, xa, xb, _K(seq), px=2.0).mean()
    off = cv2.Rodrigues(np.array([0.0, np.radians(2.0), 0.0]))[0] @ R_true
    wrong = sparse.sampson_agreement(off, t_true, xa, xb, _K(seq), px=2.0).mean()
    assert right > 0.95  # measured 1.000
    assert wrong < 0.5  # measured 0.329
    # the scale of t does not matter, only its direction
    assert sparse.sampson_agreement(R_true, 1e-3 * t_true, xa, xb, _K(seq), px=2.0).mean() == right


def test_registration_by_pnp_against_the_map_depth(seq):
    """Slot 1 starts at the identity; PnP on slot 0's keypoints lifted with its (true) depth
    places it at the true position, in the map's scale, and initialises its depth."""
    buf = KeyframeBuffer(2, SIZE, torch.as_tensor(seq.intrinsics, dtype=torch.float32), BLOCKS)
    for k in (0, J):
        buf.append(k, float(k), {})
    buf.poses[0] = se3.inv(torch.as_tensor(seq.poses_c2w[0], dtype=torch.float32))
    buf.disps[0] = sensor_disparity(seq.depths[0], BLOCKS, "cpu", torch.float32)
    placed = SparseRegistrar(BLOCKS, lambda k: _image(seq.images[k])).register(buf, 1, [0])
    assert placed is not None and placed.reference == 0
    assert placed.inliers >= 165  # measured 249
    position = se3.inv(buf.poses[1].double())[:3].numpy()
    assert np.linalg.norm(position - seq.poses_c2w[J][:3]) < 0.0068  # measured 4.5 mm of 2.35 m
    true_disp = sensor_disparity(seq.depths[J], BLOCKS, "cpu", torch.float32)
    assert float(((buf.disps[1] - true_disp).abs() / true_disp).median()) < 0.083  # measured 0.055


def test_no_registration_without_matches(seq):
    """A blank frame has no keypoints: no pose is made up for it."""
    buf = KeyframeBuffer(2, SIZE, torch.as_tensor(seq.intrinsics, dtype=torch.float32), BLOCKS)
    buf.append(0, 0.0, {})
    buf.append(1, 1.0, {})
    buf.disps[0] = sensor_disparity(seq.depths[0], BLOCKS, "cpu", torch.float32)
    before = buf.poses[1].clone()
    blank = torch.full((3, *SIZE), 128, dtype=torch.uint8)
    registrar = SparseRegistrar(BLOCKS, lambda k: _image(seq.images[0]) if k == 0 else blank)
    assert registrar.register(buf, 1, [0]) is None
    assert registrar.bootstrap(buf, 0, 1) is None
    assert torch.equal(buf.poses[1], before)


def test_rotation_agreement_checks_a_pose_without_baseline(seq):
    """A camera that only turns (5 degrees, no translation) has no epipolar geometry; the
    rotation's homography tells its true rotation from one 2 degrees off."""
    c2w = seq.c2w_matrices()[0]
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(5.0), 0.0]))[0]
    turned, _ = synthetic.render(seq.scene, c2w @ turn, seq.intrinsics, SIZE, 2)
    gray = [cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in (seq.images[0], turned)]
    a, b = (sparse.detect(g, 2000) for g in gray)
    pairs = sparse.match(a, b, 0.8)
    xa, xb = a.xy[pairs[:, 0]], b.xy[pairs[:, 1]]
    R_true = turn[:3, :3].T  # x_1 = R x_0
    off = cv2.Rodrigues(np.array([0.0, np.radians(2.0), 0.0]))[0] @ R_true
    right = sparse.rotation_agreement(R_true, xa, xb, _K(seq), px=2.0).mean()
    wrong = sparse.rotation_agreement(off, xa, xb, _K(seq), px=2.0).mean()
    assert right > 0.95  # measured 0.997 of 1046 matches
    assert wrong < 0.05  # measured 0.000
