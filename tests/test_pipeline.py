"""End to end through the CLI: accuracy on the shipped synthetic example and on real KITTI
frames, the output files, and every kind of bad input (exit code 2, one line, nothing written)."""

import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from lgu_recon.cli import main
from lgu_recon.eval.metrics import evaluate
from lgu_recon.io.trajectory import read_tum
from lgu_recon.synthetic import render_sequence, write_tum_folder

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "room"
KITTI = ROOT.parent / "shared" / "data" / "kitti07_first160"


def run_cli(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def example_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("example")
    outs = {}
    for mode, extra in (("mono", ["--mono"]), ("rgbd", [])):
        out = base / mode
        r = run_cli(EXAMPLE, "--out", out, "--quiet", *extra)
        assert r.exit_code == 0, r.output
        outs[mode] = out
    return outs


def test_outputs_written(example_runs):
    out = example_runs["mono"]
    for name in ("trajectory.txt", "keyframes.txt", "report.json", "trajectory.png", "tracking.png", "log.txt",
                 "points.ply", "mesh.ply", "sparse/0/cameras.bin", "sparse/0/images.bin",
                 "sparse/0/points3D.bin"):
        assert (out / name).is_file(), name
    assert len(list((out / "images").iterdir())) == 30  # the images the COLMAP model describes
    traj = read_tum(out / "trajectory.txt")
    gt = read_tum(EXAMPLE / "groundtruth.txt")
    assert np.array_equal(traj.timestamps, gt.timestamps)  # every input frame, input timestamps
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == 30 and 2 <= report["keyframes"] <= 30
    assert report["scale"] == "arbitrary"
    assert report["matcher"] == "classical"
    assert report["config"]["matcher"]["classical"]["remeasure"] == "auto"  # as asked
    assert report["input_kind"] == "video" and report["matcher_options"]["remeasure"] == 2.0  # mono
    assert report["matcher_options"]["scale"] == 1.0  # 160x120 at half: fewer than SCALE_AUTO_MIN_PX
    assert ("matcher.classical auto: remeasure 2.0 grid px, flow scale 1 for mono video at 320x240"
            in (out / "log.txt").read_text())
    assert report["working_resolution"] == {"height": 240, "width": 320}
    assert report["intrinsics_source"].startswith("calib.txt")
    assert report["calibration"] == {  # a given calibration stays as it is (--intrinsics auto)
        "estimated": False, "source": report["intrinsics_source"],
        "initial": dict(zip(("fx", "fy", "cx", "cy"), (277.128129, 277.128129, 159.5, 119.5)))}
    assert set(report["wall_time_s"]) >= {"loading", "tracking", "global_ba", "filling", "total"}
    assert report["peak_memory_mb"] > 0
    profile = report["profile"]
    assert list(profile) == ["loading", "tracking", "global_ba", "filling", "sparse", "maps", "writing"]
    assert profile["loading"]["frames"] == profile["tracking"]["frames"] == 30
    assert profile["global_ba"]["frames"] == profile["maps"]["frames"] == report["keyframes"]
    assert profile["filling"]["frames"] == 30 - report["keyframes"]
    assert profile["sparse"]["frames"] == 30
    assert all(profile[k]["seconds"] == report["wall_time_s"][k] for k in profile)
    assert all(0 < profile[k]["peak_rss_mb"] <= report["peak_memory_mb"] for k in profile)
    assert "profile: loading" in (out / "log.txt").read_text()
    assert report["maps"]["message"] is None
    assert report["sparse"]["images"] == 30 and report["sparse"]["min_observations_per_image"] >= 50
    residual = [f["residual_px"] for f in report["per_frame"]]
    assert all(r is not None and 0 <= r < 2.0 for r in residual), residual  # measured: at most 1.37 px
    assert not list(out.parent.glob(".*partial*"))


def test_the_sparse_models_warnings_are_in_the_report(tmp_path, monkeypatch):
    """What the log warns of the model (images with few observations) is in report.json too."""
    from lgu_recon.recon import sparse_model

    monkeypatch.setattr(sparse_model, "MIN_OBSERVATIONS", 10**9)  # every image has too few
    r = run_cli(EXAMPLE, "--out", tmp_path / "out", "--quiet", "--no-mesh", "--mono")
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    few = [w for w in report["warnings"] if "30 images have under 1000000000 measured observations" in w]
    assert len(few) == 1 and report["sparse"]["warnings"] == few
    assert few[0] in (tmp_path / "out" / "log.txt").read_text()


def test_photos_are_measured_again_after_each_grid_pixel(tmp_path):
    """``remeasure: auto`` is settled by the kind of input: the example's frames taken as photos
    are re-measured after 1 grid px (monocular video after 2: test_outputs_written)."""
    out = tmp_path / "photos"
    r = run_cli(EXAMPLE, "--out", out, "--quiet", "--no-maps", "--mono", "--kind", "photos",
                "--end", "8")
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    assert report["input_kind"] == "photos" and report["matcher_options"]["remeasure"] == 1.0


@pytest.mark.skipif(shutil.which("colmap") is None, reason="COLMAP CLI not installed "
                    "(apt-get install colmap); skipping stereo_fusion on OUT/dense")
def test_colmap_stereo_fusion_continues_from_the_dense_workspace(example_runs, tmp_path):
    """COLMAP's own fusion reads OUT/dense (our keyframe depth and normals as its geometric
    maps) and its cloud lies on the room's true surfaces, placed by the run's metric poses."""
    import subprocess

    import trimesh

    from lgu_recon.eval.metrics import associate, umeyama
    from lgu_recon.synthetic import make_scene, surface_distance
    from helpers.limits import HANG_TIMEOUT_S  # stereo_fusion takes about a second here

    out = example_runs["rgbd"]
    dense = out / "dense"
    assert (dense / "stereo" / "patch-match.cfg").is_file() and (dense / "sparse" / "images.bin").is_file()
    fused = tmp_path / "fused.ply"
    run = subprocess.run(["colmap", "stereo_fusion", "--workspace_path", str(dense), "--input_type",
                          "geometric", "--output_path", str(fused)], capture_output=True, text=True,
                         timeout=HANG_TIMEOUT_S)
    assert run.returncode == 0, run.stderr[-2000:]
    xyz = np.asarray(trimesh.load(fused).vertices, dtype=np.float64)
    est, gt = read_tum(out / "trajectory.txt"), read_tum(EXAMPLE / "groundtruth.txt")
    ie, ig = associate(est.timestamps, gt.timestamps, 0.02)
    s, R, t = umeyama(est.matrices()[ie][:, :3, 3], gt.matrices()[ig][:, :3, 3], with_scale=False)
    distance = surface_distance(make_scene(0), xyz @ R.T + t)  # examples/room is seed 0
    assert len(xyz) > 15600, len(xyz)  # measured 23308 points
    # m; measured median 3.6 mm (90th percentile 8.6 mm), the bar is 1 cm
    assert np.median(distance) < 0.0054, np.median(distance)


def test_mono_ate_on_synthetic(example_runs):
    est = read_tum(example_runs["mono"] / "trajectory.txt")
    r = evaluate(est, read_tum(EXAMPLE / "groundtruth.txt"), "sim3")
    assert r.ate_over_path < 0.00089  # measured 0.060 % of the 2.8 m path (0.26 % unrefined)


def test_rgbd_is_metric_without_scale_alignment(example_runs):
    out = example_runs["rgbd"]
    report = json.loads((out / "report.json").read_text())
    assert report["scale"] == "metric"
    assert report["matcher_options"]["remeasure"] == 1.0  # auto, for RGB-D video
    offset = report["sensor_depth"]["colour_offset"]  # the example's depth is registered
    assert not offset["misregistered"] and abs(offset["dx_px"]) < 0.5 and abs(offset["dy_px"]) < 0.5, offset
    r = evaluate(read_tum(out / "trajectory.txt"), read_tum(EXAMPLE / "groundtruth.txt"), "se3")
    # measured 0.0155 % on 23d23e2 (0.0131 % on fba704d, its motion filter unseeded; 0.025 %
    # with filler.flow_scale 0.5 on 3cbe2ee; 0.063 % without the prior for depth-tracked
    # centres; 0.080 % without the point-to-plane term; 0.30 % before filled frames got depth)
    assert r.ate_over_path < 0.0002
    r = evaluate(read_tum(out / "trajectory.txt"), read_tum(EXAMPLE / "groundtruth.txt"), "sim3")
    assert abs(r.scale - 1.0) < 0.0002  # measured 0.00015 (0.0016 without the point-to-plane term)
    # filled frames start from their sensor depth, so their edges measured both ways agree
    frames = json.loads((out / "report.json").read_text())["per_frame"]
    filled = [f["confidence"] for f in frames if f["status"] == "filled"]
    assert min(filled) > 0.35  # measured 0.52 (0.018 when they started from depth 1 m)


def test_rgbd_tracks_through_flying_pixels(tmp_path):
    """The room's depth with flying pixels at every depth edge: the robust BA tracks as from the
    true depth (measured 0.0177 %; 0.055 % without the point-to-plane term, whose planarity test
    leaves the flying pixels out; masking the edges instead gave 0.18 %)."""
    from lgu_recon import synthetic as syn

    scene = syn.render_sequence(n_frames=30, size=(240, 320), seed=0)
    rng = np.random.default_rng(0)
    depths = np.stack([syn.flying_pixels(d, rng) for d in scene.depths])
    syn.write_tum_folder(dataclasses.replace(scene, depths=depths), tmp_path / "room")
    r = run_cli(tmp_path / "room", "--out", tmp_path / "out", "--quiet", "--no-maps")
    assert r.exit_code == 0, r.output
    result = evaluate(read_tum(tmp_path / "out" / "trajectory.txt"),
                      read_tum(tmp_path / "room" / "groundtruth.txt"), "se3")
    assert result.ate_over_path < 0.00027, result.ate_over_path  # measured 0.0177 % of the path


def test_rgbd_tolerates_depth_misregistered_against_colour(tmp_path):
    """The room's Kinect-class depth 3 px right of the colour (a wrong depth-to-colour
    registration): the point-to-plane term aligns depth with depth, which the shift does not
    bias, so the flow's error through the shifted keyframe depth moves the poses less.  Measured
    metric ATE 2.91 mm (4.25 mm without the term; 1.36 mm registered).  Tolerated, and reported:
    the depth edges against the colour's gradients measure the shift, and the run warns."""
    import cv2

    from lgu_recon import synthetic as syn

    scene = syn.render_sequence(n_frames=30, size=(240, 320), seed=0)
    rng = np.random.default_rng(0)
    shift = np.float32([[1, 0, 3], [0, 1, 0]])
    depths = np.stack([cv2.warpAffine(syn.sensor_depth(d, scene.intrinsics, rng, syn.DepthNoise()).astype(np.float32),
                                      shift, (320, 240), flags=cv2.INTER_NEAREST, borderValue=0)
                       for d in scene.depths])
    syn.write_tum_folder(dataclasses.replace(scene, depths=depths), tmp_path / "room")
    r = run_cli(tmp_path / "room", "--out", tmp_path / "out", "--quiet", "--no-maps")
    assert r.exit_code == 0, r.output
    result = evaluate(read_tum(tmp_path / "out" / "trajectory.txt"),
                      read_tum(tmp_path / "room" / "groundtruth.txt"), "se3")
    assert result.ate_rmse < 0.0044, result.ate_rmse  # m; measured 2.91 mm
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    offset = report["sensor_depth"]["colour_offset"]
    assert offset["misregistered"] and abs(offset["dx_px"] - 3) < 0.5 and abs(offset["dy_px"]) < 0.5, offset
    assert any("off the colour" in w and "align-depth-to-colour" in w for w in report["warnings"])


def test_eval_command(example_runs, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(example_runs["rgbd"], out)
    r = run_cli("eval", out, "--gt", EXAMPLE / "groundtruth.txt")
    assert r.exit_code == 0, r.output
    assert "se3" in r.output  # metric run -> SE3 alignment by default
    assert (out / "eval.json").is_file() and (out / "eval.png").is_file()


def test_refined_intrinsics_replace_a_wrong_calibration(tmp_path):
    """--intrinsics refine with a focal length 3 % too long: tracking estimates it, the model's
    adjustment refines it with a radial k1 (SIMPLE_RADIAL, COLMAP's own default), the model
    carries the refined camera, the dense workspace its undistorted PINHOLE, and the log says
    by how much the focal moved."""
    import pycolmap

    true = np.loadtxt(EXAMPLE / "calib.txt")
    calib = tmp_path / "calib.txt"
    calib.write_text(" ".join(f"{v:.6f}" for v in true[:4] * [1.03, 1.03, 1.0, 1.0]))
    out = tmp_path / "out"
    r = run_cli(EXAMPLE, "--out", out, "--quiet", "--end", "12", "--mono", "--calib", calib,
                "--intrinsics", "refine")
    assert r.exit_code == 0, r.output
    report = json.loads((out / "report.json").read_text())
    tracked = report["calibration"]["estimate"]["fx"] / true[0] - 1
    assert report["calibration"]["estimated"] and 0 < tracked < 0.03  # tracking: measured +2.26 %
    section = report["sparse"]["intrinsics"]
    assert section["refined"] and section["mode"] == "refine"
    # measured +0.747 % (started 3 % off; +0.054 % where the model refined the focal alone: k1
    # costs precision where the lens is a pinhole, as in COLMAP; +1.146 % when its adjustment
    # stopped at a relative cost change of 1e-4, the poses' tolerance)
    assert abs(section["fx"] / true[0] - 1) < 0.0112
    camera = pycolmap.Reconstruction(str(out / "sparse/0")).cameras[1]
    assert camera.model.name == section["model"] == "SIMPLE_RADIAL"
    np.testing.assert_allclose([camera.focal_length_x, camera.focal_length_y],
                               [section["fx"], section["fy"]], rtol=1e-12)
    assert abs(section["distortion"]["k1"]) < 0.005  # the example is a pinhole: measured +0.0035
    dense = pycolmap.Reconstruction(str(out / "dense/sparse")).cameras[1]
    assert dense.model.name == report["maps"]["dense"]["camera"] == "PINHOLE"
    log = (out / "log.txt").read_text()
    tracked_px = report["calibration"]["estimate"]["fx"]
    assert f"focal length estimated by tracking: {tracked_px:.1f} px" in log  # the two steps, logged
    assert f"focal length refined by {100 * section['focal_change']:+.2f} %" in log  # -1.50 %


def test_overwrite_replaces_and_refuses(example_runs, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(example_runs["mono"], out)
    before = (out / "trajectory.txt").read_text()
    r = run_cli(EXAMPLE, "--out", out, "--quiet", "--end", "12")
    assert r.exit_code == 2
    assert r.output.strip().count("\n") == 0 and "exists" in r.output and "--overwrite" in r.output
    assert (out / "trajectory.txt").read_text() == before  # untouched
    r = run_cli(EXAMPLE, "--out", out, "--quiet", "--end", "12", "--overwrite", "--mono")
    assert r.exit_code == 0, r.output
    assert len(read_tum(out / "trajectory.txt")) == 12


# --- bad input -----------------------------------------------------------------------------

def _images(folder: Path, n: int, size=(64, 48)):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(n):
        cv2.imwrite(str(folder / f"{k:04d}.png"), rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))


def _copy_example(dst: Path, n: int | None = None) -> Path:
    shutil.copytree(EXAMPLE, dst)
    return dst


def _static_sequence(dst: Path) -> Path:
    write_tum_folder(render_sequence(n_frames=10, path="static"), dst)
    return dst


def _bad_calib(dst: Path, text: str) -> Path:
    _copy_example(dst)
    (dst / "calib.txt").write_text(text)
    return dst


def _corrupt(dst: Path) -> Path:
    _copy_example(dst)
    (dst / "rgb" / "000003.png").write_bytes(b"not a png")
    return dst


def _mixed(dst: Path) -> Path:
    _images(dst, 9)
    _images(dst / "x", 1, size=(80, 48))
    shutil.move(dst / "x" / "0000.png", dst / "0009.png")
    (dst / "x").rmdir()
    return dst


def _depth_mismatch(dst: Path) -> Path:
    _copy_example(dst)
    depth = dst / "depth_only"
    depth.mkdir()
    for p in sorted((dst / "depth").iterdir())[:5]:
        shutil.copy(p, depth / p.name)
    return dst


BAD = {
    "missing folder": (lambda d: d / "nope", [], "nope"),
    "empty folder": (lambda d: (d / "empty").mkdir() or d / "empty", [], "empty"),
    "no images": (lambda d: (d / "txt").mkdir() or (d / "txt" / "a.txt").write_text("x") and d / "txt", [], "txt"),
    "corrupt image": (lambda d: _corrupt(d / "seq"), [], "000003.png"),
    "mixed sizes": (lambda d: _mixed(d / "mixed"), [], "0009.png"),
    "calib count": (lambda d: _bad_calib(d / "seq", "300 300 160"), [], "calib.txt"),
    "calib focal": (lambda d: _bad_calib(d / "seq", "0 300 160 120"), [], "calib.txt"),
    "depth mismatch": (lambda d: _depth_mismatch(d / "seq"), ["--depth", "DEPTH"], "depth_only"),
    "too few frames": (lambda d: _copy_example(d / "seq"), ["--end", "4"], "warm-up"),
    "static camera": (lambda d: _static_sequence(d / "static"), [], "never moves"),
    "export size": (lambda d: _copy_example(d / "seq"), ["--export-size", "huge"], "--export-size"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input(case, tmp_path):
    make, extra, needle = BAD[case]
    inp = make(tmp_path)
    extra = [str(inp / "depth_only") if a == "DEPTH" else a for a in extra]
    out = tmp_path / "out"
    r = run_cli(inp, "--out", out, "--quiet", *extra)
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert needle in lines[0]
    assert not out.exists()
    assert not list(tmp_path.glob(".out.partial*"))


# --- real data -----------------------------------------------------------------------------

def test_kitti_end_to_end(tmp_path):
    if not KITTI.is_dir():
        pytest.skip(f"{KITTI} not found: the shared KITTI sequence is only on the developers' machines")
    out = tmp_path / "kitti"
    r = run_cli(KITTI, "--out", out, "--pipeline", "kitti", "--quiet")
    assert r.exit_code == 0, r.output
    est = read_tum(out / "trajectory.txt")
    assert len(est) == 160
    res = evaluate(est, read_tum(KITTI / "groundtruth.txt"), "sim3")
    assert res.ate_rmse < 0.43, res.ate_rmse  # m; measured 0.2916, unrefined 0.3145 (COLMAP: 0.50 m)
    # the model's figures (COLMAP 4.2 on the same frames: 0.479 px, track 9.22)
    sparse = json.loads((out / "report.json").read_text())["sparse"]
    assert sparse["images"] == 160 and sparse["min_observations_per_image"] > 271  # measured 407
    assert sparse["mean_reprojection_error_px"] < 0.417  # px; measured 0.278
    assert sparse["mean_track_length"] > 6.2  # measured 9.37
