"""The black border that undistortion leaves is neither matched nor mapped.

A pincushion lens (k1 > 0) undistorted onto its own camera matrix leaves black corners: pixels
of the working image that come from outside the original.  Their edge is a strong, static
contrast, so a matcher that saw it would pull every frame towards standing still.
"""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import torch
from click.testing import CliRunner

from lgu_recon.cli import main
from lgu_recon.eval.metrics import evaluate
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.io.frames import open_sequence
from lgu_recon.io.trajectory import read_tum
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.slam.graph import clear_of_border
from lgu_recon.slam.registration import SparseRegistrar

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "room"
K1 = 0.25  # the corners of the 320x240 room come from 10 % beyond its frame


def distorted_room(tmp_path: Path, k1: float = K1) -> Path:
    """The shipped room (monocular) as a lens with radial distortion ``k1`` would see it, with
    its calibration; the ground truth is unchanged."""
    room = tmp_path / "room"
    shutil.copytree(EXAMPLE, room, ignore=shutil.ignore_patterns("depth", "depth.txt"))
    fx, fy, cx, cy = np.loadtxt(EXAMPLE / "calib.txt")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    for f in sorted((room / "rgb").glob("*.png")):
        image = cv2.imread(str(f))
        H, W = image.shape[:2]
        xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        pinhole = cv2.undistortPoints(np.stack([xs, ys], -1).reshape(-1, 1, 2), K,
                                      np.array([k1, 0, 0, 0]), P=K).reshape(H, W, 2)
        cv2.imwrite(str(f), cv2.remap(image, pinhole[..., 0], pinhole[..., 1], cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REFLECT))
    (room / "calib.txt").write_text(f"{fx} {fy} {cx} {cy} {k1} 0 0 0\n")
    return room


def test_valid_region_is_what_undistortion_fills_from_the_image(tmp_path):
    seq = open_sequence(distorted_room(tmp_path))
    valid = seq.valid
    assert valid is not None and valid.shape == seq.size
    assert not valid[0, 0] and not valid[-1, -1] and valid[120, 160] and valid[120, 40]
    assert 0.10 < 1 - valid.mean() < 0.17  # measured 13.8 % of the pixels
    black = (seq[0].image == 0).all(-1)
    # measured: 9847 black pixels, 7 of them in the valid region (dark texture), out of 10632
    # invalid ones (the rest are blends of image and border)
    assert valid[black].sum() < 20 and black.sum() > 0.85 * (~valid).sum()
    assert open_sequence(EXAMPLE, use_depth=False).valid is None  # no distortion, no border


def test_border_cells_and_correspondences_landing_there_are_dropped():
    valid = torch.ones(24, 32, dtype=torch.bool)
    valid[:, :5] = False  # the leftmost 5 working columns
    cells = BLOCKS.cells_inside(valid, margin=0)
    assert cells.shape == (3, 4) and not cells[:, 0].any() and cells[:, 1:].all()
    assert not BLOCKS.cells_inside(valid, margin=4)[:, 1].any()  # within 4 px of the border
    targets = torch.zeros(1, 3, 4, 2)
    targets[0, :, :, 0] = torch.tensor([1.0, 0.2, 2.0, 9.0])  # lands in column 1, 0, 2, outside
    ok = clear_of_border(cells, targets)[0]
    assert ok.tolist() == [[False, False, True, True]] * 3


def test_no_keypoint_in_the_border(tmp_path):
    seq = open_sequence(distorted_room(tmp_path))
    buf = KeyframeBuffer(2, seq.size, torch.as_tensor(seq.intrinsics), BLOCKS, valid=seq.valid)
    buf.append(0, 0.0, {})
    image = lambda k: torch.from_numpy(seq[k].image).permute(2, 0, 1)
    for valid, expect_border in ((None, True), (seq.valid, False)):
        xy = SparseRegistrar(BLOCKS, image, valid=valid).keypoints(buf, 0).xy
        near = cv2.dilate((~seq.valid).astype(np.uint8), np.ones((5, 5), np.uint8))
        on_border = near[np.rint(xy[:, 1]).astype(int), np.rint(xy[:, 0]).astype(int)].sum()
        # measured: 46 of 1798 keypoints within 2 px of the border unmasked, 0 of 1634 masked
        assert (on_border > 30) == expect_border, on_border


def test_distorted_video_tracks_as_the_pinhole_one(tmp_path):
    room = distorted_room(tmp_path)
    out = tmp_path / "out"
    r = CliRunner().invoke(main, [str(room), "--out", str(out), "--quiet", "--no-mesh"],
                           catch_exceptions=False)
    assert r.exit_code == 0, r.output
    e = evaluate(read_tum(out / "trajectory.txt"), read_tum(room / "groundtruth.txt"), "sim3")
    # measured 0.078 % of the path (the pinhole room: 0.082 %; before the refinement of
    # measured tracks 0.23 %; on 31e8673, with the border matched: 0.73 %, and masked: 0.29 %)
    assert e.ate_over_path < 0.0012
    depth = json.loads((out / "report.json").read_text())["maps"]["depth"]
    assert "undistortion border dropped" in depth["source"]
    # without the mask the estimate covers every pixel (1.0); the border is 13.8 % of them
    assert depth["valid_fraction"] <= 0.862
