"""Self-calibration: the focal hypotheses, and runs without a calibration that find the focal
length from the images or say that the motion does not observe it."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from lgu_recon.cli import main
from lgu_recon.config.options import CalibrationConfig
from lgu_recon.eval.camera import Camera, exported_cameras, ray_error_px
from lgu_recon.eval.metrics import evaluate
from lgu_recon.io.colmap import read_array
from lgu_recon.geometry.grid import BLOCKS
from lgu_recon.io.trajectory import read_tum
from lgu_recon.slam.buffer import KeyframeBuffer
from lgu_recon.io.calib import Calibration, guess_calibration
from lgu_recon.slam.calibration import (INLIERS, RESIDUAL, FocalCalibrator, estimates_focal,
                                        focal_of_fov, fov_of_focal, hypotheses)
from lgu_recon.synthetic import render_sequence, write_tum_folder

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti07_first160"
KITTI_FOCAL = 707.0912  # its calib.txt, input pixels


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


def uncalibrated(tmp_path: Path, path: str, n: int, hfov: float = 75.0):
    """A synthetic 320x240 sequence (no depth) with its calib.txt removed; returns the folder
    and the true intrinsics."""
    seq = render_sequence(n_frames=n, size=(240, 320), hfov_deg=hfov, path=path, seed=0)
    folder = tmp_path / path
    write_tum_folder(seq, folder, depth=False)
    (folder / "calib.txt").unlink()
    return folder, seq.intrinsics


def test_field_of_view_and_focal_are_inverse():
    assert focal_of_fov(90.0, 320) == pytest.approx(160.0, rel=1e-12)
    assert fov_of_focal(focal_of_fov(63.0, 1000), 1000) == pytest.approx(63.0, rel=1e-12)


def test_auto_estimates_only_a_nominal_focal():
    exif, guessed = guess_calibration(4000, 3000, 26.0), guess_calibration(4000, 3000, None)
    given = Calibration(fx=3000.0, fy=3000.0, cx=1999.5, cy=1499.5, source="calib.txt")
    assert exif.nominal and exif.exif and guessed.nominal and not given.nominal
    auto = CalibrationConfig()
    assert estimates_focal(auto, exif.nominal) and not estimates_focal(auto, given.nominal)
    assert estimates_focal(CalibrationConfig(intrinsics="refine"), given.nominal)
    assert not estimates_focal(CalibrationConfig(intrinsics="fixed"), guessed.nominal)
    scaled = exif.with_focal_scale(1.1, 1.1, "estimated")
    assert scaled.fx == pytest.approx(1.1 * exif.fx) and not scaled.nominal
    assert (scaled.cx, scaled.cy, scaled.dist) == (exif.cx, exif.cy, exif.dist)


def test_hypotheses_span_the_range_in_steps():
    h = hypotheses(384.0, 320, [30.0, 120.0], 0.1)
    assert h[0] == 384.0  # the given focal first
    grid = np.array(h[1:])
    steps = np.diff(np.log(grid)) / math.log(1.1)
    # one step apart, two across the gap left around the given focal
    assert set(np.round(steps, 9)) == {1.0, 2.0}
    assert fov_of_focal(grid[0], 320) == pytest.approx(120.0)
    assert 30.0 <= fov_of_focal(grid[-1], 320) < fov_of_focal(grid[-1] / 1.1, 320)
    assert np.all(np.abs(np.log(grid / 384.0)) > 0.5 * math.log(1.1))


def test_chosen_focal_is_the_centre_of_the_near_best():
    buf = KeyframeBuffer(2, (240, 320), torch.tensor([384.0, 384.0, 159.5, 119.5]), BLOCKS)
    cal = FocalCalibrator(CalibrationConfig(), buf)
    for f, count in ((180.0, 900), (200.0, 1000), (220.0, 995), (240.0, 950)):
        cal.record(f, count, INLIERS)
    assert cal.best() == pytest.approx(math.sqrt(200.0 * 220.0))  # 995 is within 1 % of 1000
    cal.tried.clear()
    for f, residual in ((180.0, 0.5), (200.0, 0.4), (220.0, None)):
        cal.record(f, residual, RESIDUAL)
    assert cal.best() == pytest.approx(200.0, rel=1e-12) and cal.tried[-1]["value"] == math.inf
    cal.set_focal(cal.best())
    np.testing.assert_allclose(buf.working_intrinsics(), [200.0, 200.0, 159.5, 119.5], rtol=1e-6)


def test_uncalibrated_video_finds_its_focal_length(tmp_path):
    """A hand-held walk at 75 degrees across, no calibration: the guess (1.2 * 320 px, 45 degrees)
    is 84 % too long; tracking finds the focal and tracks as if calibrated."""
    folder, true = uncalibrated(tmp_path, "walk", 40)
    out = tmp_path / "out"
    r = run_cli(folder, "--out", out, "--quiet", "--no-maps")
    assert r.exit_code == 0, r.output
    section = json.loads((out / "report.json").read_text())["calibration"]
    assert section["estimated"] and section["converged"]
    assert section["initial"]["fx"] == pytest.approx(384.0)
    # one focal: fx and fy scaled by one factor exactly, so the model keeps square pixels
    assert section["estimate"]["fx"] == section["estimate"]["fy"]
    error = section["estimate"]["fx"] / true[0] - 1
    assert abs(error) < 0.0071, error  # measured +0.47 % (209.5 px, true 208.5 px)
    assert section["relative_std"] < 0.0011  # measured 0.07 %
    assert len(section["hypotheses"]) == 20
    assert section["distortion"].startswith("not estimated")  # --no-maps: no model, no lens
    res = evaluate(read_tum(out / "trajectory.txt"), read_tum(folder / "groundtruth.txt"), "sim3")
    assert res.ate_rmse < 0.0089, res.ate_rmse  # m; measured 0.0059
    log = (out / "log.txt").read_text()
    assert "focal length estimated by tracking: 209." in log

    fixed = tmp_path / "fixed"  # --intrinsics fixed keeps the guess
    r = run_cli(folder, "--out", fixed, "--quiet", "--no-maps", "--end", "12", "--intrinsics", "fixed")
    assert r.exit_code == 0, r.output
    report = json.loads((fixed / "report.json").read_text())
    assert not report["calibration"]["estimated"] and "estimate" not in report["calibration"]
    assert report["intrinsics"]["fx"] == pytest.approx(384.0)


def test_pure_translation_says_the_focal_is_not_observed(tmp_path):
    """A camera that only translates does not observe its focal length (a longer one with a
    proportionally shorter sideways motion explains the same flow): the run says so and names
    --calib instead of reporting a focal it cannot know."""
    folder, _ = uncalibrated(tmp_path, "slide", 30)
    out = tmp_path / "out"
    r = run_cli(folder, "--out", out, "--quiet", "--no-maps")
    assert r.exit_code == 0, r.output
    section = json.loads((out / "report.json").read_text())["calibration"]
    assert not section["converged"]
    assert section["relative_std"] > 0.12  # measured 0.184 (the walk's: 0.0007)
    warning = [line for line in (out / "log.txt").read_text().splitlines()
               if "did not converge" in line]
    assert len(warning) == 1 and "WARNING" in warning[0] and "--calib" in warning[0]
    assert "did not converge" in " ".join(json.loads((out / "report.json").read_text())["warnings"])


def test_kitti_without_its_calibration(tmp_path):
    """KITTI 07's first 160 frames with calib.txt withheld (issue 16's bar): the focal within 2 %,
    the trajectory as good as the calibrated run's (0.3145 m with the kitti preset)."""
    if not KITTI.is_dir():
        pytest.skip(f"{KITTI} not found: the shared KITTI sequence is only on the developers' machines")
    folder = tmp_path / "kitti"
    (folder / "rgb").mkdir(parents=True)
    for image in sorted((KITTI / "rgb").iterdir()):
        (folder / "rgb" / image.name).symlink_to(image)
    (folder / "rgb.txt").write_text((KITTI / "rgb.txt").read_text())
    out = tmp_path / "out"
    r = run_cli(folder, "--out", out, "--quiet", "--no-maps", "--pipeline", "kitti")
    assert r.exit_code == 0, r.output
    section = json.loads((out / "report.json").read_text())["calibration"]
    assert section["converged"]
    error = section["estimate"]["fx"] / KITTI_FOCAL - 1
    assert abs(error) < 0.021, error  # measured -1.41 % (697.1 px)
    res = evaluate(read_tum(out / "trajectory.txt"), read_tum(KITTI / "groundtruth.txt"), "sim3")
    assert res.ate_rmse < 0.47, res.ate_rmse  # m; measured 0.3178


def test_uncalibrated_distorting_lens_is_found_and_tracked_again(tmp_path):
    """The walk at 70 degrees through a barrel lens (k1 -0.15: points move by up to 20 px, 10 %
    of the half-diagonal), no calibration.  The first pass tracks a pinhole and its focal search,
    fooled by the bending, picks a focal far too long; the sparse model finds the lens (focal and
    k1), the run says so and tracks again on the images undistorted with it; the second model
    estimates what is left.  Exported: the images undistorted with the first estimate, their
    SIMPLE_RADIAL camera in sparse/0, a PINHOLE dense workspace."""
    import pycolmap

    dist = (-0.15, 0.0, 0.0, 0.0)
    seq = render_sequence(n_frames=30, size=(240, 320), hfov_deg=70.0, path="walk", seed=0,
                          dist=dist[:2])
    folder = tmp_path / "lens"
    write_tum_folder(seq, folder, depth=False)
    (folder / "calib.txt").unlink()
    out = tmp_path / "out"
    r = run_cli(folder, "--out", out, "--quiet")
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    section, model = report["calibration"], report["sparse"]["intrinsics"]
    first = section["first_pass"]
    assert first["largest_shift_px"] > 0.05 * 200  # the lens bends more than the threshold
    assert first["distortion"]["k1"] < -0.1  # measured -0.155
    retracked = [w for w in report["warnings"] if "tracking again" in w]
    assert len(retracked) == 1 and "k1 -0.15" in retracked[0]
    log = (out / "log.txt").read_text()
    assert log.count("tracking again on the images undistorted") == 1
    # the camera the export describes, against the true lens, ray by ray (eval.camera)
    stages = exported_cameras(report)
    assert len(stages) == 2 and stages[0].intrinsics[0] == first["model_focal"]
    error = ray_error_px(Camera(tuple(seq.intrinsics), dist), stages, (240, 320))
    assert error["mean"] < 1.95 and error["max"] < 8.1, error  # px; measured 1.89, 7.00
    # measured +1.25 % alone, +1.27 % after the suite's earlier tests (+1.14 % alone before the
    # proximity search went on past the pairs it suppressed; the first pass: +6.5 %)
    assert abs(model["fx"] / seq.intrinsics[0] - 1) < 0.019
    res = evaluate(read_tum(out / "trajectory.txt"), read_tum(folder / "groundtruth.txt"), "sim3")
    assert res.ate_rmse < 0.0032, res.ate_rmse  # m; measured 0.0021 (one pass: 0.0143)
    camera = pycolmap.Reconstruction(str(out / "sparse" / "0")).cameras[1]
    assert camera.model.name == "SIMPLE_RADIAL"
    dense = pycolmap.Reconstruction(str(out / "dense" / "sparse")).cameras[1]
    assert dense.model.name == "PINHOLE" and report["maps"]["dense"]["camera"] == "PINHOLE"
    name = sorted((out / "dense" / "stereo" / "depth_maps").iterdir())[0]
    depth = read_array(name)
    assert depth.shape == (dense.height, dense.width) and (depth > 0).mean() > 0.2
