"""Sensor depth that misleads (lgu_recon.io.sensor_depth): flying pixels at depth edges and
depth beyond the sensor's range are dropped and counted; noise and holes are not edges; depth
shifted against the colour is measured and reported."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lgu_recon import synthetic as syn
from lgu_recon.config.options import SensorOptions
from lgu_recon.io.frames import open_sequence
from lgu_recon.io.sensor_depth import colour_offset, depth_edges, offset_warning, sensor_report


@pytest.fixture(scope="module")
def room():
    return syn.render_sequence(n_frames=8, size=(240, 320), seed=0)


def test_flying_pixels_are_dropped(room):
    """Every pixel on a depth edge of the room made a flying pixel (a depth between the two
    surfaces): they are dropped, with the band of pixels on both sides of each edge."""
    rng = np.random.default_rng(0)
    flying = caught = others = others_dropped = 0
    for depth in room.depths:
        mixed = syn.flying_pixels(depth, rng)
        fly = mixed != depth
        edges = depth_edges(mixed, SensorOptions())
        flying += fly.sum()
        caught += (fly & edges).sum()
        others += (~fly).sum()
        others_dropped += (~fly & edges).sum()
    assert flying > 20000  # 20617
    assert caught / flying > 0.998  # measured 0.9987
    assert others_dropped / others < 0.054  # measured 0.036: the pixels beside the edges
    assert not depth_edges(mixed, SensorOptions(edge_ratio=None)).any()


def test_noise_and_holes_are_not_edges():
    """A wall at 5 m with the noise of the model (sigma 4.1 cm): the 3x3 spans stay under
    6 sigma but for a few (measured: 98 of 76800 pixels dropped, 0.13 %); a hole's border keeps
    its depth."""
    rng = np.random.default_rng(0)
    sensor = SensorOptions()
    wall = (5.0 + rng.standard_normal((240, 320)) * sensor.sigma(5.0)).astype(np.float32)
    assert depth_edges(wall, sensor).sum() <= 147  # measured 98
    holed = np.full((240, 320), 2.0, np.float32)
    holed[100:140, 100:140] = 0
    assert not depth_edges(holed, sensor).any()


def test_depth_beyond_the_range_is_dropped_and_counted(room, tmp_path):
    """Depth beyond the sensor's range is 0 in every read of a frame, the rest untouched, and the
    report counts the pixels of both from the loading pass."""
    syn.write_tum_folder(room, tmp_path)
    whole, cut = open_sequence(tmp_path), open_sequence(tmp_path, depth_max=5.0)
    beyond = [f.depth > 5.0 for f in whole]
    far = sum(int(b.sum()) for b in beyond)
    for frame, kept, b in zip(cut, whole, beyond):
        assert (frame.depth[b] == 0).all() and np.array_equal(frame.depth[~b], kept.depth[~b])
    report = sensor_report(cut.depth_stats, SensorOptions(range_max=5.0))
    pixels = sum(f.depth.size for f in whole)
    valid = sum(int((f.depth > 0).sum()) for f in whole)
    assert report["frames"] == len(room.images) and report["range_max"] == 5.0
    assert far > 0 and report["beyond_range_dropped"] == pytest.approx(far / pixels, abs=1e-4)
    assert report["valid_fraction"] == pytest.approx(valid / pixels, abs=1e-4)
    assert sensor_report(open_sequence(tmp_path, use_depth=False).depth_stats, SensorOptions()) is None


@pytest.mark.parametrize("noise", [False, True])
@pytest.mark.parametrize("shift", [(0, 0), (3, 0), (0, -2), (-4, 3)])
def test_depth_shifted_against_the_colour_is_measured(room, shift, noise):
    """The room's depth moved by ``shift`` px against its colour (a depth camera not registered
    to the colour one), exact or with Kinect-class noise and holes along the edges: the check
    finds the shift to a fraction of a pixel and calls it misregistered; registered depth is not."""
    rng = np.random.default_rng(0)
    move = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    frames = []
    for image, depth in zip(room.images, room.depths):
        if noise:
            depth = syn.sensor_depth(depth, room.intrinsics, rng, syn.DepthNoise())
        frames.append((image, cv2.warpAffine(depth.astype(np.float32), move, depth.shape[::-1],
                                             flags=cv2.INTER_NEAREST, borderValue=0)))
    offset = colour_offset(frames, SensorOptions())
    assert offset.frames == len(frames)
    # measured: within 0.05 px exact, 0.26 px noisy (the holes' fill)
    assert abs(offset.dx - shift[0]) < 0.39 and abs(offset.dy - shift[1]) < 0.39, offset
    assert offset.misregistered == (shift != (0, 0)), offset
    warning = offset_warning(offset, "room")
    assert (warning is None) == (shift == (0, 0))
    if warning:
        assert warning.startswith("room: the depth lies") and "align-depth-to-colour" in warning
