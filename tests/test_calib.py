"""Calibration files, EXIF focal lengths and the focal-length guess (lgu_recon.io.calib)."""

import numpy as np
import pytest
from PIL import Image

from lgu_recon.errors import InputError
from lgu_recon.io.calib import (
    EXIF_IFD_TAG,
    FOCAL_35MM_TAG,
    Calibration,
    exif_focal_35mm,
    guess_calibration,
    read_calib,
)


def write_text(path, text):
    path.write_text(text)
    return path


def test_reads_four_values_with_default_source(tmp_path):
    path = write_text(tmp_path / "calib.txt", "707.1 706.9 601.9 183.1\n")
    calib = read_calib(path)
    assert (calib.fx, calib.fy, calib.cx, calib.cy) == (707.1, 706.9, 601.9, 183.1)
    assert calib.dist == ()
    assert not calib.guessed
    assert calib.source == f"calib.txt ({path})"


@pytest.mark.parametrize("n_dist", [4, 5, 8])
def test_reads_distortion_coefficients(tmp_path, n_dist):
    dist = [0.1 * (i + 1) for i in range(n_dist)]
    path = write_text(tmp_path / "c.txt", " ".join(map(str, [500, 510, 320, 240, *dist])))
    assert read_calib(path).dist == pytest.approx(tuple(dist))


def test_values_may_span_lines_with_comments(tmp_path):
    text = "# camera 0\n500 510   # focal\n\n320\t240 # principal point\n-0.2 0.05 0 0\n"
    calib = read_calib(write_text(tmp_path / "calib.txt", text))
    assert (calib.fx, calib.fy, calib.cx, calib.cy) == (500, 510, 320, 240)
    assert calib.dist == (-0.2, 0.05, 0.0, 0.0)


def test_custom_source(tmp_path):
    path = write_text(tmp_path / "cam.txt", "1 1 0 0")
    assert read_calib(path, source=f"--calib {path}").source == f"--calib {path}"


def test_matrix():
    k = Calibration(fx=500.0, fy=510.0, cx=320.0, cy=240.0).matrix()
    assert k.dtype == np.float64
    np.testing.assert_array_equal(k, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])


@pytest.mark.parametrize(
    "text, expected",
    [
        ("500 500 320 240 0.1", "expected 4, 8, 9 or 12 numbers"),
        ("500 500 320 240 0.1", "found 5"),
        ("0 500 320 240", "focal lengths must be positive"),
        ("500 -1 320 240", "focal lengths must be positive"),
        ("500 500 320 abc", "'abc' is not a number"),
        ("500 nan 320 240", "nan or inf"),
        ("500 500 inf 240", "nan or inf"),
        ("", "found 0"),
    ],
)
def test_bad_file_raises_input_error_naming_it(tmp_path, text, expected):
    path = write_text(tmp_path / "mycalib.txt", text)
    with pytest.raises(InputError) as error:
        read_calib(path)
    assert "mycalib.txt" in str(error.value)
    assert expected in str(error.value)
    assert "\n" not in str(error.value)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="nocalib.txt.*not found"):
        read_calib(tmp_path / "nocalib.txt")


def test_guess_without_exif():
    calib = guess_calibration(640, 480, None)
    assert calib.guessed
    assert calib.fx == calib.fy == pytest.approx(1.2 * 640)
    assert (calib.cx, calib.cy) == (319.5, 239.5)
    assert calib.source.startswith("guessed: 1.2*max(W, H)")


def test_guess_from_exif_35mm_focal():
    calib = guess_calibration(480, 640, 28.0)
    assert not calib.guessed
    assert calib.fx == calib.fy == pytest.approx(28.0 / 36.0 * 640)
    assert (calib.cx, calib.cy) == (239.5, 319.5)
    assert calib.source.startswith("EXIF 35mm-equivalent focal 28 mm")


def test_exif_focal_35mm(tmp_path):
    exif = Image.Exif()
    exif.get_ifd(EXIF_IFD_TAG)[FOCAL_35MM_TAG] = 28
    Image.new("RGB", (64, 48)).save(tmp_path / "tagged.jpg", exif=exif)
    Image.new("RGB", (64, 48)).save(tmp_path / "plain.jpg")
    (tmp_path / "garbage.jpg").write_bytes(b"not an image")
    assert exif_focal_35mm(tmp_path / "tagged.jpg") == 28.0
    assert exif_focal_35mm(tmp_path / "plain.jpg") is None
    assert exif_focal_35mm(tmp_path / "garbage.jpg") is None
    assert exif_focal_35mm(tmp_path / "missing.jpg") is None
