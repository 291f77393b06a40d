"""Input loading into a Sequence (lgu_recon.io.frames): layouts, timestamps, selection, decoding,
calibration lookup, undistortion, working resolution, depth and the InputError of each bad input."""

import tracemalloc
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image, ImageOps

from lgu_recon.errors import InputError
from lgu_recon.io.calib import EXIF_IFD_TAG, FOCAL_35MM_TAG, read_calib
from lgu_recon.io.decode import (WorkingResolution, decode_image, scale_intrinsics, to_rgb8,
                                 working_resolution)
from lgu_recon.io.frames import open_sequence
from lgu_recon.io.sources import associate_nearest, natural_sort_key, sort_frame_files

KITTI = Path("/work/shared/data/kitti07_first160")


# --- helpers ---------------------------------------------------------------------------------


def write_images(folder, names, size=(48, 64), value=lambda i: 10 * i + 5):
    """Write ``(H, W) = size`` 8-bit colour images filled with ``value(i)``; returns the paths."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, name in enumerate(names):
        path = folder / name
        assert cv2.imwrite(str(path), np.full((*size, 3), value(i), np.uint8))
        paths.append(path)
    return paths


def write_depth(path, metres, depth_scale=5000.0):
    """Write an ``(H, W)`` metres array as a 16-bit depth PNG."""
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.round(np.asarray(metres) * depth_scale).astype(np.uint16))


def write_tum(root, times, size=(48, 64)):
    """A TUM-style folder: rgb/NNN.png listed in rgb.txt with ``times``."""
    names = [f"{i:03d}.png" for i in range(len(times))]
    write_images(root / "rgb", names, size)
    lines = ["# timestamp filename"] + [f"{t:.6f} rgb/{n}" for t, n in zip(times, names)]
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    return root


def gaussian_blob(size, centre, sigma):
    """``(H, W) uint8`` image of a Gaussian at ``centre`` (x, y) in pixel-centre coordinates."""
    ys, xs = np.mgrid[0 : size[0], 0 : size[1]]
    blob = np.exp(-((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2) / (2 * sigma**2))
    return np.round(255 * blob).astype(np.uint8)


def centroid(image):
    """Intensity-weighted centroid (x, y) of an ``(H, W)`` image."""
    weights = image.astype(np.float64)
    ys, xs = np.mgrid[0 : image.shape[0], 0 : image.shape[1]]
    return np.array([(weights * xs).sum(), (weights * ys).sum()]) / weights.sum()


def input_error(**kwargs):
    """Open a sequence that must fail; returns the one-line InputError message."""
    path = kwargs.pop("path")
    with pytest.raises(InputError) as error:
        open_sequence(path, **kwargs)
    message = str(error.value)
    assert "\n" not in message
    return message


# --- ordering and timestamps -----------------------------------------------------------------


def test_natural_sort():
    names = ["img10.png", "img2.png", "IMG1.png", "img1b.png"]
    assert sorted(names, key=natural_sort_key) == ["IMG1.png", "img1b.png", "img2.png", "img10.png"]


def test_numeric_stems_sort_by_value():
    paths = [Path(n) for n in ["1.5.png", "1.25.png", "10.png", "2.png"]]
    assert [p.name for p in sort_frame_files(paths)] == ["1.25.png", "1.5.png", "2.png", "10.png"]


def test_image_folder_natural_order_index_timestamps(tmp_path):
    write_images(tmp_path / "shots", ["img10.png", "img2.JPG", "img1.jpeg"])
    (tmp_path / "shots" / "readme.txt").write_text("not an image")
    seq = open_sequence(tmp_path / "shots")
    assert [p.name for p in seq.image_paths] == ["img1.jpeg", "img2.JPG", "img10.png"]
    assert seq.timestamp_source == "frame index"
    np.testing.assert_array_equal(seq.timestamps, [0, 1, 2])
    assert seq.name == "shots" and seq.source == tmp_path / "shots"
    assert [f.index for f in seq] == [0, 1, 2] and len(seq) == 3 and seq[-1].index == 2


def test_timestamps_from_rgb_txt(tmp_path):
    seq = open_sequence(write_tum(tmp_path / "tum", [10.5, 10.6, 10.75]))
    assert seq.timestamp_source == "rgb.txt"
    np.testing.assert_allclose(seq.timestamps, [10.5, 10.6, 10.75])
    assert seq.timestamps.dtype == np.float64
    assert seq.name == "tum"


def test_timestamps_from_times_txt(tmp_path):
    write_images(tmp_path, ["a.png", "b.png", "c.png"])
    (tmp_path / "times.txt").write_text("0.000000e+00\n1.036e-01\n2.07e-01\n")
    seq = open_sequence(tmp_path)
    assert seq.timestamp_source == "times.txt"
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1036, 0.207])


def test_times_txt_count_mismatch(tmp_path):
    write_images(tmp_path, ["a.png", "b.png", "c.png"])
    (tmp_path / "times.txt").write_text("0.0\n0.1\n")
    assert "times.txt" in input_error(path=tmp_path)


def test_timestamps_from_numeric_file_names(tmp_path):
    write_images(tmp_path, ["1305031102.175304.png", "1305031102.211214.png"])
    seq = open_sequence(tmp_path)
    assert seq.timestamp_source == "file names"
    np.testing.assert_allclose(seq.timestamps, [1305031102.175304, 1305031102.211214])


def test_folder_with_rgb_dir_but_no_rgb_txt(tmp_path):
    write_images(tmp_path / "scene" / "rgb", ["0.png", "1.png"])
    (tmp_path / "scene" / "calib.txt").write_text("100 100 31.5 23.5\n")
    seq = open_sequence(tmp_path / "scene")
    assert len(seq) == 2 and seq.name == "scene"
    assert seq.calibration.fx == 100 and "calib.txt" in seq.calibration.source
    assert seq.timestamp_source == "file names"


# --- selection -------------------------------------------------------------------------------


def test_start_end_stride_decodes_only_selected(tmp_path):
    paths = write_images(tmp_path, [f"f{i}.png" for i in range(10)])
    for i in (0, 1, 3, 4, 6, 7, 9):
        paths[i].write_bytes(b"garbage")  # never decoded
    done = []
    seq = open_sequence(
        tmp_path, start=2, end=9, stride=3, progress=lambda d, t: done.append((d, t))
    )
    assert [p.name for p in seq.image_paths] == ["f2.png", "f5.png", "f8.png"]
    np.testing.assert_array_equal(seq.timestamps, [2, 5, 8])
    assert [f.index for f in seq] == [0, 1, 2]
    assert [int(f.image[0, 0, 0]) for f in seq] == [25, 55, 85]
    assert done == [(1, 3), (2, 3), (3, 3)]


def test_frames_are_read_when_used_not_held(tmp_path):
    """Opening and reading a folder of 40 frames holds a few frames, not all 40: the traced
    peak of a pass over them stays under 11 frames' images (CACHED_FRAMES = 4 kept, and the
    decoding's copies of one; measured 7.3 frames)."""
    write_images(tmp_path, [f"f{i:02d}.png" for i in range(40)], size=(240, 320), value=lambda i: 5 * i)
    frame_bytes = 240 * 320 * 3
    tracemalloc.start()
    try:
        seq = open_sequence(tmp_path)
        means = [float(f.image.mean()) for f in seq]
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert means == [5.0 * i for i in range(40)]
    assert peak < 11 * frame_bytes, peak / frame_bytes


def test_depth_median_comes_from_the_histogram_within_its_bin(tmp_path):
    """The median depth that checks --depth-scale is counted as the frames load (a histogram,
    not every depth held): within half a bin (0.12 %) of numpy's median of all the depth."""
    rng = np.random.default_rng(0)
    metres = [rng.uniform(0.4, 9.0, (48, 64)) * (rng.random((48, 64)) > 0.2) for _ in range(3)]
    root = write_tum(tmp_path / "tum", [0.0, 0.1, 0.2])
    lines = []
    for i, m in enumerate(metres):
        write_depth(root / "depth" / f"{i}.png", m)
        lines.append(f"{i / 10:.1f} depth/{i}.png")
    (root / "depth.txt").write_text("\n".join(lines) + "\n")
    seq = open_sequence(root)
    depth = np.stack([f.depth for f in seq])
    exact = np.median(depth[depth > 0])
    assert seq.depth_stats.median() == pytest.approx(exact, rel=1.2e-3)
    assert seq.depth_stats.valid == int((depth > 0).sum()) and seq.depth_stats.frames == 3


@pytest.mark.parametrize(
    "selection, expected",
    [
        (dict(start=5), "no frames selected"),
        (dict(start=2, end=2), "empty frame selection"),
        (dict(stride=0), "stride"),
        (dict(start=-1), "start"),
    ],
)
def test_bad_selection(tmp_path, selection, expected):
    write_images(tmp_path / "imgs", ["a.png", "b.png"])
    message = input_error(path=tmp_path / "imgs", **selection)
    assert expected in message
    if expected == "no frames selected":
        assert "imgs" in message


# --- decoding --------------------------------------------------------------------------------


def test_grayscale_input_gives_three_equal_channels(tmp_path):
    gray = np.arange(48 * 64, dtype=np.uint32).reshape(48, 64) % 256
    cv2.imwrite(str(tmp_path / "g.png"), gray.astype(np.uint8))
    image = open_sequence(tmp_path).frames[0].image
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    np.testing.assert_array_equal(image[..., 0], gray)
    np.testing.assert_array_equal(image[..., 1], image[..., 0])
    np.testing.assert_array_equal(image[..., 2], image[..., 0])


def test_to_rgb8_conversions():
    bgra = np.zeros((2, 2, 4), np.uint8)
    bgra[..., 0], bgra[..., 3] = 200, 7  # blue, alpha
    np.testing.assert_array_equal(to_rgb8(bgra)[0, 0], [0, 0, 200])
    sixteen = np.array([[0, 257 * 128, 65535]], np.uint16)
    np.testing.assert_array_equal(to_rgb8(sixteen)[0, :, 0], [0, 128, 255])
    with pytest.raises(ValueError):
        to_rgb8(np.zeros((2, 2, 3), np.float32))


def test_colour_image_is_rgb(tmp_path):
    bgr = np.zeros((48, 64, 3), np.uint8)
    bgr[..., 0] = 255  # blue in OpenCV's BGR order
    cv2.imwrite(str(tmp_path / "blue.png"), bgr)
    np.testing.assert_array_equal(open_sequence(tmp_path).frames[0].image[0, 0], [0, 0, 255])


# --- working resolution and intrinsics -------------------------------------------------------


def test_working_resolution_kitti_example():
    res = working_resolution((370, 1226))
    assert res == WorkingResolution((370, 1226), (244, 807), (2, 3), (240, 800))


def test_working_resolution_never_upscales_but_crops_to_multiple_of_8():
    assert working_resolution((50, 70)) == WorkingResolution((50, 70), (50, 70), (1, 3), (48, 64))


def test_working_resolution_exact_size():
    res = working_resolution((480, 640), working_size=(200, 400))
    assert res.size == res.scaled == (200, 400) and res.crop_offset == (0, 0)
    assert res.scale_xy == (400 / 640, 200 / 480)
    with pytest.raises(InputError, match="multiples of 8"):
        working_resolution((480, 640), working_size=(201, 400))


def test_scale_intrinsics_pixel_centre_convention():
    res = WorkingResolution((100, 200), (50, 50), (1, 2), (48, 48))
    k = scale_intrinsics(np.array([100.0, 80.0, 99.5, 49.5]), res)
    np.testing.assert_allclose(k, [25.0, 40.0, 24.5 - 2, 24.5 - 1])


@pytest.mark.parametrize(
    "original, options",
    [((480, 640), dict(working_size=(200, 400))), ((474, 634), dict(target_area=100_000))],
)
def test_scaled_intrinsics_project_where_resized_pixel_is(tmp_path, original, options):
    fx, fy, cx, cy = 500.0, 520.0, 311.3, 241.7
    point = np.array([0.31, -0.22, 2.0])
    pixel = np.array([fx * point[0] / point[2] + cx, fy * point[1] / point[2] + cy])
    cv2.imwrite(str(tmp_path / "blob.png"), gaussian_blob(original, pixel, sigma=6.0))
    (tmp_path / "calib.txt").write_text(f"{fx} {fy} {cx} {cy}\n")
    seq = open_sequence(tmp_path, **options)
    sfx, sfy, scx, scy = seq.intrinsics
    expected = np.array([sfx * point[0] / point[2] + scx, sfy * point[1] / point[2] + scy])
    # a convention error (cx * s instead of (cx + 0.5) * s - 0.5) would be off by about 0.2 px
    # measured 0.0027 px (worst of the two sizes)
    np.testing.assert_allclose(centroid(seq.frames[0].image[..., 0]), expected, rtol=0, atol=0.0040)
    assert seq.original_size == original
    assert seq.size == working_resolution(original, **options).size


def test_undistortion_moves_pixels_as_undistort_points_says(tmp_path):
    # k1 mild enough for cv2.undistortPoints' few fixed-point iterations to be exact to 0.001 px
    fx, fy, cx, cy, k1 = 400.0, 400.0, 319.5, 239.5, -0.1
    distorted = np.array([560.0, 400.0])
    cv2.imwrite(str(tmp_path / "blob.png"), gaussian_blob((480, 640), distorted, sigma=1.5))
    (tmp_path / "calib.txt").write_text(f"{fx} {fy} {cx} {cy} {k1} 0 0 0\n")
    seq = open_sequence(tmp_path, working_size=(480, 640))
    k = read_calib(tmp_path / "calib.txt").matrix()
    expected = cv2.undistortPoints(distorted[None, None], k, np.array([k1, 0, 0, 0]), P=k)[0, 0]
    assert np.linalg.norm(expected - distorted) > 12  # measured 18.1 px
    # measured 0.0041 px
    np.testing.assert_allclose(centroid(seq.frames[0].image[..., 0]), expected, rtol=0, atol=0.0061)
    np.testing.assert_allclose(seq.intrinsics, [fx, fy, cx, cy])


# --- calibration lookup ----------------------------------------------------------------------


def test_calib_txt_in_parent_and_calib_argument_override(tmp_path):
    write_images(tmp_path / "seq" / "image_0", ["0.png"])
    (tmp_path / "seq" / "calib.txt").write_text("300 300 31.5 23.5")
    seq = open_sequence(tmp_path / "seq" / "image_0")
    assert seq.calibration.fx == 300 and seq.warnings == []
    override = tmp_path / "mine.txt"
    override.write_text("250 260 30 20")
    seq = open_sequence(tmp_path / "seq" / "image_0", calib=override)
    assert seq.calibration.fy == 260 and seq.calibration.source == f"--calib {override}"


def test_missing_calib_argument(tmp_path):
    write_images(tmp_path, ["0.png"])
    assert "nope.txt" in input_error(path=tmp_path, calib=tmp_path / "nope.txt")


def test_principal_point_outside_image_warns(tmp_path):
    write_images(tmp_path, ["0.png"])
    (tmp_path / "calib.txt").write_text("500 500 601.9 183.1")
    assert "principal point" in open_sequence(tmp_path).warnings[0]


def test_exif_focal_used_without_calib_file(tmp_path):
    exif = Image.Exif()
    exif.get_ifd(EXIF_IFD_TAG)[FOCAL_35MM_TAG] = 27
    for i in range(2):
        Image.new("RGB", (72, 48), (90, 90, 90)).save(tmp_path / f"{i}.jpg", exif=exif)
    seq = open_sequence(tmp_path)
    assert seq.calibration.fx == pytest.approx(27 / 36 * 72)
    assert not seq.calibration.guessed and seq.warnings == []
    assert "EXIF" in seq.calibration.source


def test_guessed_focal_warning(tmp_path):
    write_images(tmp_path, ["0.png"], size=(48, 64))
    seq = open_sequence(tmp_path)
    assert seq.calibration.guessed
    assert seq.calibration.fx == pytest.approx(1.2 * 64)
    assert len(seq.warnings) == 1
    assert seq.warnings[0].startswith("no calibration found: assumed focal 1.2*max(W, H) = 76.8 px")
    assert "--calib" in seq.warnings[0]


# --- depth -----------------------------------------------------------------------------------


def test_tum_depth_association_and_scale(tmp_path):
    root = write_tum(tmp_path / "tum", [1.0, 2.0, 3.0])
    depth_times = [0.99, 1.6, 2.015, 2.4, 3.019]
    lines = []
    for i, t in enumerate(depth_times):
        metres = np.full((48, 64), i + 1.0)
        metres[0, 0] = 0.0
        write_depth(root / "depth" / f"{i}.png", metres)
        lines.append(f"{t} depth/{i}.png")
    (root / "depth.txt").write_text("\n".join(lines))
    seq = open_sequence(root)
    assert seq.has_depth
    assert [float(f.depth[5, 5]) for f in seq] == [1.0, 3.0, 5.0]
    assert all(f.depth.dtype == np.float32 and f.depth[0, 0] == 0 for f in seq)
    assert not open_sequence(root, use_depth=False).has_depth
    assert open_sequence(root, use_depth=False).frames[0].depth is None


def test_tum_depth_missing_for_selected_frame(tmp_path):
    root = write_tum(tmp_path / "tum", [1.0, 2.0, 3.0])
    for i in range(3):
        write_depth(root / "depth" / f"{i}.png", np.ones((48, 64)))
    (root / "depth.txt").write_text("1.0 depth/0.png\n2.05 depth/1.png\n3.0 depth/2.png\n")
    assert "depth.txt" in input_error(path=root)
    assert len(open_sequence(root, stride=2)) == 2  # frame at t=2.0 is not selected


def test_associate_nearest():
    refs = np.array([3.0, 1.0, 2.0])
    queries = np.array([0.5, 1.01, 2.49, 2.99])
    np.testing.assert_array_equal(associate_nearest(queries, refs, 0.02), [-1, 1, -1, 0])
    np.testing.assert_array_equal(associate_nearest(np.array([1.0]), np.array([1.01]), 0.02), [0])
    np.testing.assert_array_equal(associate_nearest(np.array([1.0]), np.array([]), 0.02), [-1])


def test_depth_dir_scale_and_nearest_resize(tmp_path):
    write_images(tmp_path / "imgs", ["0.png", "1.png"], size=(48, 64))
    checker = np.where((np.indices((48, 64)).sum(axis=0) // 3) % 2, 1.5, 0.0)
    for i in range(2):
        write_depth(tmp_path / "d" / f"d{i}.png", checker * (i + 1), depth_scale=1000.0)
    seq = open_sequence(tmp_path / "imgs", depth_dir=tmp_path / "d", depth_scale=1000.0,
                        working_size=(24, 40))
    assert seq.has_depth and seq.frames[1].depth.shape == (24, 40)
    assert set(np.unique(seq.frames[0].depth)) <= {0.0, 1.5}
    assert set(np.unique(seq.frames[1].depth)) == {0.0, 3.0}


def test_depth_dir_count_mismatch(tmp_path):
    write_images(tmp_path / "imgs", ["0.png", "1.png", "2.png"])
    for i in range(2):
        write_depth(tmp_path / "mydepth" / f"{i}.png", np.ones((48, 64)))
    assert "mydepth" in input_error(path=tmp_path / "imgs", depth_dir=tmp_path / "mydepth")


def test_depth_size_mismatch(tmp_path):
    write_images(tmp_path / "imgs", ["0.png"], size=(48, 64))
    write_depth(tmp_path / "d" / "small.png", np.ones((24, 32)))
    assert "small.png" in input_error(path=tmp_path / "imgs", depth_dir=tmp_path / "d")


# --- bad inputs ------------------------------------------------------------------------------


def test_missing_folder(tmp_path):
    assert "nothere" in input_error(path=tmp_path / "nothere")


def test_empty_folder(tmp_path):
    (tmp_path / "emptydir").mkdir()
    assert "emptydir" in input_error(path=tmp_path / "emptydir")


def test_folder_without_images(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "notes.txt").write_text("hello")
    message = input_error(path=tmp_path / "docs")
    assert "docs" in message and "no images" in message


def test_corrupt_image(tmp_path):
    write_images(tmp_path, ["a.png"])
    (tmp_path / "x.png").write_bytes(b"\x00garbage bytes, not a png")
    message = input_error(path=tmp_path)
    assert "x.png" in message and "cannot decode image" in message


def test_mixed_image_sizes(tmp_path):
    write_images(tmp_path, ["a.png"], size=(48, 64))
    write_images(tmp_path, ["b.png"], size=(48, 80))
    message = input_error(path=tmp_path)
    assert "a.png" in message and "b.png" in message and "80x48" in message


def test_rgb_txt_lists_missing_file(tmp_path):
    root = write_tum(tmp_path / "tum", [1.0, 2.0])
    (root / "rgb" / "001.png").unlink()
    message = input_error(path=root)
    assert "rgb.txt" in message and "001.png" in message


def test_non_video_file(tmp_path):
    (tmp_path / "photo.png").write_bytes(b"x")
    assert "photo.png" in input_error(path=tmp_path / "photo.png")


# --- video -----------------------------------------------------------------------------------


def test_video_timestamps_from_fps_and_stride(tmp_path):
    path = tmp_path / "drive.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for i in range(7):
        writer.write(np.full((48, 64, 3), 30 * i, np.uint8))
    writer.release()
    (tmp_path / "calib.txt").write_text("60 60 31.5 23.5")
    seq = open_sequence(path, stride=2)
    assert seq.name == "drive" and seq.timestamp_source == "video fps"
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.2, 0.4, 0.6])
    assert seq.image_paths == [None] * 4 and seq.calibration.fx == 60
    # measured 1.33 grey levels off (MJPG coding)
    np.testing.assert_allclose([f.image.mean() for f in seq], [0, 60, 120, 180], atol=2.0)
    assert len(open_sequence(path, start=1, end=4)) == 3
    assert "drive.avi" in input_error(path=path, start=7)
    # read again by position, backwards too (the video is opened again): the same frames
    again = open_sequence(path, stride=2, start=1)
    means = [again[i].image.mean() for i in (2, 0, 1)]
    np.testing.assert_allclose(means, [150, 30, 90], atol=2.0)
    assert [again[i].timestamp for i in (2, 0)] == pytest.approx([0.5, 0.1])


def test_unreadable_video(tmp_path):
    (tmp_path / "broken.mp4").write_bytes(b"definitely not a video file" * 10)
    assert "broken.mp4" in input_error(path=tmp_path / "broken.mp4")


# --- real data -------------------------------------------------------------------------------


def test_real_kitti_sequence():
    if not KITTI.is_dir():
        pytest.skip(f"{KITTI} not present")
    seq = open_sequence(KITTI)
    assert len(seq) == 160 and seq.size == (240, 800) and seq.original_size == (370, 1226)
    assert seq.frames[-1].image.shape == (240, 800, 3)
    calib = read_calib(KITTI / "calib.txt")
    expected = scale_intrinsics(np.array([calib.fx, calib.fy, calib.cx, calib.cy]),
                                working_resolution((370, 1226)))
    np.testing.assert_allclose(seq.intrinsics, expected)
    rgb_times = [float(line.split()[0]) for line in (KITTI / "rgb.txt").read_text().splitlines()
                 if line.strip() and not line.startswith("#")]
    assert seq.timestamp_source == "rgb.txt"
    np.testing.assert_allclose(seq.timestamps, rgb_times)
    assert seq.warnings == [] and not seq.has_depth


# --- suspicious input ------------------------------------------------------------------------


def test_non_increasing_rgb_txt_names_the_line(tmp_path):
    message = input_error(path=write_tum(tmp_path / "tum", [0.0, 0.2, 0.1]))
    assert "rgb.txt line 4" in message and "0.100000 does not come after 0.200000" in message


def test_repeated_times_txt_timestamp_names_the_line(tmp_path):
    write_images(tmp_path, ["a.png", "b.png", "c.png"])
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.1\n")
    message = input_error(path=tmp_path)
    assert "times.txt line 3" in message


@pytest.mark.parametrize("times, kind", [([0.0, 0.033, 0.067], "video"), ([0.0, 1.0, 2.0], "photos"),
                                         ([0.0, 0.4, 0.8], "video"), ([0.0, 0.5, 1.0], "photos")])
def test_kind_from_the_capture_times(tmp_path, times, kind):
    assert open_sequence(write_tum(tmp_path / "tum", times)).kind == kind


def test_images_without_capture_times_are_photos(tmp_path):
    write_images(tmp_path, ["a.png", "b.png"])
    seq = open_sequence(tmp_path)
    assert seq.timestamp_source == "frame index" and seq.kind == "photos"


@pytest.mark.parametrize("scale, ok", [(5000.0, True), (1000.0, True), (1.0, False), (1e6, False)])
def test_depth_scale_that_gives_no_camera_depth_names_the_flag(tmp_path, scale, ok):
    """2 m of depth written with 5000 units per metre: read with 1000 it is 10 m (plausible),
    with 1 it is 10 km and with 1e6 1 cm (neither is)."""
    root = write_tum(tmp_path / "tum", [1.0, 2.0])
    for i in range(2):
        write_depth(root / "depth" / f"{i}.png", np.full((48, 64), 2.0))
    (root / "depth.txt").write_text("1.0 depth/0.png\n2.0 depth/1.png\n")
    if ok:
        assert open_sequence(root, depth_scale=scale).has_depth
    else:
        assert "--depth-scale" in input_error(path=root, depth_scale=scale)


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_is_applied(tmp_path, orientation):
    """A phone stores a portrait photo sideways with an EXIF orientation; decoded, it is upright
    exactly as PIL's reference transpose shows it."""
    rng = np.random.default_rng(orientation)
    blocks = (rng.random((3, 5, 3)) * 255).astype(np.uint8)  # 8x8 blocks survive JPEG
    upright = np.repeat(np.repeat(blocks, 8, axis=0), 8, axis=1)
    path = tmp_path / "photo.jpg"
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(upright).save(path, exif=exif, quality=100)
    expected = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB")).astype(int)
    decoded = decode_image(path)
    assert decoded.shape == expected.shape
    assert np.abs(decoded.astype(int) - expected).max() <= 4  # two JPEG decoders
    if orientation in (5, 6, 7, 8):
        assert decode_image(path).shape[:2] == (40, 24)
