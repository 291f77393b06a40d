"""The COLMAP export: a model of tracks measured in the images, checked against the synthetic
room's true poses and surfaces and read back by pycolmap and COLMAP's own CLI."""

import dataclasses
import filecmp
import re
import shutil
import subprocess

import numpy as np
import pycolmap
import pytest

from lgu_recon import synthetic as syn
from lgu_recon.config.options import SparseOptions
from lgu_recon.io import colmap
from lgu_recon.recon.sparse_model import build_sparse, model_report
from helpers.oracle import ground_truth_inputs
from helpers.limits import HANG_TIMEOUT_S  # COLMAP's tools take under 10 s here

N_FRAMES, SIZE = 12, (120, 160)
KEYFRAMES = np.arange(0, N_FRAMES, 3)
COLMAP = shutil.which("colmap")
needs_colmap = pytest.mark.skipif(
    COLMAP is None, reason="COLMAP CLI not installed (apt-get install colmap); skipping the check "
    "that COLMAP's own tools read the model")


def _export(scene, out, refine):
    """The sparse model of the room tracked perfectly (true poses and depth), written to ``out``."""
    result, seq = ground_truth_inputs(scene, KEYFRAMES, metric=True)
    frames = np.arange(N_FRAMES)
    names = [f"{i:06d}.png" for i in frames]
    options = dataclasses.replace(SparseOptions(), export_size="working", refine=refine)
    model = build_sparse(result, seq, frames, names, options, out / "images")
    colmap.write_model(model.reconstruction, out / "sparse" / "0")
    return model_report(model)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Triangulated with the true poses, not adjusted: what is measured is the tracks alone."""
    scene = syn.render_sequence(n_frames=N_FRAMES, size=SIZE, seed=1)
    out = tmp_path_factory.mktemp("workspace")
    report, warnings = _export(scene, out, refine=False)
    return out, report, scene, warnings


def _model(out):
    return pycolmap.Reconstruction(str(out / "sparse" / "0"))


def _frame(image) -> int:
    return int(image.name.split(".")[0])


def test_model_holds_every_frame_with_its_pose(workspace):
    out, report, scene, warnings = workspace
    rec = _model(out)
    assert rec.num_reg_images() == N_FRAMES == report["images"]
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.height, cam.width) == SIZE
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        assert (out / "images" / image.name).is_file()
        world_from_cam = image.cam_from_world().inverse().matrix()
        np.testing.assert_allclose(world_from_cam, scene.c2w_matrices()[_frame(image)][:3], atol=1e-9)
    assert warnings == []


def test_camera_projects_the_rendered_pixel_centres(workspace):
    """The renderer casts the ray of pixel ``(row, col)`` through its centre; COLMAP puts that
    centre at ``(col + 0.5, row + 0.5)``.  The surface point the ray hits, projected by the
    exported camera and pose, must land there: this pins focal length and principal point
    (and the half-pixel shift between the conventions) without the export's own formula."""
    out, _, scene, _ = workspace
    rec = _model(out)
    rows, cols = np.meshgrid(np.arange(0, SIZE[0], 7), np.arange(0, SIZE[1], 9), indexing="ij")
    for image_id in rec.reg_image_ids()[::3]:
        image = rec.images[image_id]
        k = _frame(image)
        hit = syn.backproject(scene.depths[k], scene.c2w_matrices()[k], scene.intrinsics)[rows, cols]
        uv = np.stack([image.project_point(p) for p in hit.reshape(-1, 3)])
        want = np.stack([cols, rows], -1).reshape(-1, 2) + 0.5
        np.testing.assert_allclose(uv, want, atol=1e-12)  # px; measured 5.7e-14 (float64 rounding)


def test_every_image_has_measured_observations_in_long_tracks(workspace):
    out, report, _, _ = workspace
    rec = _model(out)
    per_image = [rec.images[i].num_points3D for i in rec.reg_image_ids()]
    assert min(per_image) == report["min_observations_per_image"] >= 451  # measured 677
    assert rec.compute_mean_track_length() == pytest.approx(report["mean_track_length"], rel=1e-3)
    assert report["mean_track_length"] >= 4.8  # measured 7.19
    assert report["points3D"] == rec.num_points3D()


def test_observations_are_where_the_renderer_sees_the_points(workspace):
    """Against the synthetic room itself: each observation is compared with the renderer's pixel
    of the same surface point, found from the track's first observation and the true depth
    there; and every Point3D lies on a true surface."""
    out, report, scene, _ = workspace
    rec = _model(out)
    T = scene.c2w_matrices()
    errors = []
    for point in rec.points3D.values():
        elements = sorted(point.track.elements, key=lambda e: e.image_id)
        first = rec.images[elements[0].image_id]
        uv0 = first.points2D[elements[0].point2D_idx].xy - 0.5
        col, row = np.clip(np.rint(uv0), 0, [SIZE[1] - 1, SIZE[0] - 1]).astype(int)
        z = scene.depths[_frame(first)][row, col]
        fx, fy, cx, cy = scene.intrinsics
        ray = np.array([(uv0[0] - cx) / fx, (uv0[1] - cy) / fy, 1.0]) * z
        xyz = T[_frame(first)][:3, :3] @ ray + T[_frame(first)][:3, 3]
        for e in elements[1:]:
            image = rec.images[e.image_id]
            true_uv, _ = syn.project(xyz[None], T[_frame(image)], scene.intrinsics)
            errors.append(np.linalg.norm(image.points2D[e.point2D_idx].xy - 0.5 - true_uv[0]))
    errors = np.asarray(errors)
    # measured median 0.225 px, 90th percentile 1.42 px (Lucas-Kanade at 160x120; the first
    # observation's depth is read at its nearest pixel, which moves its truth at depth edges)
    assert np.median(errors) < 0.34 and np.percentile(errors, 90) < 2.1, \
        (np.median(errors), np.percentile(errors, 90))
    xyz = np.stack([p.xyz for p in rec.points3D.values()])
    off_surface = syn.surface_distance(scene.scene, xyz)
    # measured median 0.0572 m: 12 frames of a slow walk at 160x120 see points under a few
    # degrees, so a tenth of a pixel is centimetres of depth
    assert np.median(off_surface) < 0.086, np.median(off_surface)
    assert report["mean_reprojection_error_px"] < 0.094  # px; measured 0.0627


def test_refinement_keeps_true_poses(tmp_path):
    """Adjusting poses that are already exact must not move them: the tracks' noise alone moves
    each camera by a small fraction of the distance between frames."""
    scene = syn.render_sequence(n_frames=N_FRAMES, size=SIZE, seed=1)
    report, _ = _export(scene, tmp_path, refine=True)
    rec = _model(tmp_path)
    T = scene.c2w_matrices()
    moved = [np.linalg.norm(rec.images[i].projection_center() - T[_frame(rec.images[i])][:3, 3])
             for i in rec.reg_image_ids()]
    step = np.median(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))
    assert max(moved) < 0.029 * step, (max(moved), step)  # measured 0.0191 steps
    assert report["mean_reprojection_error_px"] < 0.092  # px; measured 0.0610


def test_refined_intrinsics_recover_a_wrong_focal_length():
    """The adjustment refining the focal, with the true poses and a focal length 3 % too long: the
    adjustment finds the true one; the principal point is kept."""
    n = 24
    scene = syn.render_sequence(n_frames=n, size=(240, 320), seed=1)
    result, seq = ground_truth_inputs(scene, np.arange(0, n, 3), metric=True)
    true = np.asarray(seq.intrinsics).copy()
    seq.intrinsics = true * np.array([1.03, 1.03, 1.0, 1.0])
    options = dataclasses.replace(SparseOptions(), export_size="working")
    model = build_sparse(result, seq, np.arange(n), [f"{i:06d}.png" for i in range(n)], options, None,
                         refine_focal=True)
    error = model.intrinsics[:2] / true[:2] - 1
    assert np.abs(error).max() < 0.00076, error  # measured 0.050 % (one focal length)
    np.testing.assert_allclose(model.intrinsics[2:], true[2:], atol=1e-12)
    np.testing.assert_array_equal(model.view.intrinsics, model.intrinsics)  # the export's camera
    np.testing.assert_allclose(model.working_intrinsics, model.intrinsics, atol=1e-12)  # export = working
    section = model_report(model)[0]["intrinsics"]
    assert section["refined"] and section["fx"] == model.intrinsics[0]
    assert section["focal_change"] == pytest.approx((1 + error[0]) / 1.03 - 1, abs=1e-12)


def test_binary_and_text_round_trip_identical(workspace, tmp_path):
    out, _, _, _ = workspace
    rec = _model(out)
    colmap.write_model(rec, tmp_path / "text", "text")
    colmap.write_model(pycolmap.Reconstruction(str(tmp_path / "text")), tmp_path / "binary")
    names = sorted(p.name for p in (out / "sparse" / "0").iterdir())
    assert names == ["cameras.bin", "frames.bin", "images.bin", "points3D.bin", "rigs.bin"]
    for name in names:
        assert filecmp.cmp(out / "sparse" / "0" / name, tmp_path / "binary" / name, shallow=False)
    again = pycolmap.Reconstruction(str(tmp_path / "binary"))
    colmap.write_model(again, tmp_path / "text2", "text")
    for path in (tmp_path / "text").iterdir():
        assert path.read_text() == (tmp_path / "text2" / path.name).read_text()


def test_write_model_replaces_an_old_model(workspace, tmp_path):
    out, _, _, _ = workspace
    target = tmp_path / "sparse" / "0"
    target.mkdir(parents=True)
    (target / "stale.txt").write_text("old")
    colmap.write_model(_model(out), target)
    assert not (target / "stale.txt").exists() and (target / "images.bin").exists()
    assert [p.name for p in target.parent.iterdir()] == ["0"]
    with pytest.raises(ValueError, match="format"):
        colmap.write_model(_model(out), target, "json")


def test_nearest_keyframe():
    ref = colmap.nearest_keyframe(8, np.array([0, 3, 7]))
    assert ref.tolist() == [0, 0, 1, 1, 1, 1, 2, 2]


def test_workspace_names():
    from pathlib import Path

    assert colmap.workspace_image_names([Path("a/x.jpg"), Path("a/y.png")]) == ["x.jpg", "y.png"]
    assert colmap.workspace_image_names([None, None]) == ["frame_000000.png", "frame_000001.png"]
    assert colmap.workspace_image_names([Path("a/x.png"), Path("b/x.png")])[1] == "frame_000001.png"


@needs_colmap
def test_colmap_model_analyzer_reads_the_model(workspace):
    out, report, _, _ = workspace
    run = subprocess.run([COLMAP, "model_analyzer", "--path", str(out / "sparse" / "0")],
                         capture_output=True, text=True, timeout=HANG_TIMEOUT_S)
    assert run.returncode == 0, run.stderr
    text = run.stdout + run.stderr
    lines = re.findall(r"^([A-Za-z ]+):\s*([0-9.]+)", text, re.M)
    stats = {key: float(value) for key, value in lines}
    assert stats["Registered images"] == N_FRAMES
    assert stats["Points"] == report["points3D"]
    assert stats["Observations"] == report["observations"]
    assert stats["Mean track length"] == pytest.approx(report["mean_track_length"], rel=1e-3)
    error = float(re.search(r"Mean reprojection error:\s*([0-9.e+-]+)px", text).group(1))
    # COLMAP averages the points' mean errors; the report averages observations
    per_point = np.mean([p.error for p in _model(out).points3D.values()])
    assert error == pytest.approx(per_point, abs=2e-6) and error < 0.086  # px; measured 0.0570


@needs_colmap
def test_colmap_image_undistorter_prepares_a_dense_workspace(workspace, tmp_path):
    out, _, _, _ = workspace
    dense = tmp_path / "dense"
    run = subprocess.run([COLMAP, "image_undistorter", "--image_path", str(out / "images"),
                          "--input_path", str(out / "sparse" / "0"), "--output_path", str(dense)],
                         capture_output=True, text=True, timeout=HANG_TIMEOUT_S)
    assert run.returncode == 0, run.stderr
    assert len(list((dense / "images").iterdir())) == N_FRAMES
    assert (dense / "sparse" / "cameras.bin").is_file()
    assert (dense / "stereo" / "patch-match.cfg").is_file()
    undistorted = pycolmap.Reconstruction(str(dense / "sparse"))
    assert undistorted.num_reg_images() == N_FRAMES
    assert undistorted.cameras[1].model_name == "PINHOLE"


def test_keyframes_only_text_model_and_refined_trajectory(tmp_path):
    """The pipeline's stage: ``--colmap-images keyframes --colmap-format text`` registers the
    keyframes alone, and the refined poses replace the segment's, keyframes included."""
    from lgu_recon.config import load_config
    from lgu_recon.pipeline import sparse_stage

    scene = syn.render_sequence(n_frames=N_FRAMES, size=SIZE, seed=1)
    result, seq = ground_truth_inputs(scene, KEYFRAMES, metric=True)
    cfg = load_config(overrides={"maps": {"colmap_images": "keyframes", "colmap_format": "text"},
                                 "sparse": {"export_size": "working"}})
    refined, _, section, _ = sparse_stage(result, seq, cfg, tmp_path, lambda *a: None)
    assert sorted(p.name for p in (tmp_path / "images").iterdir()) == [f"{k:06d}.png" for k in KEYFRAMES]
    assert sorted(p.name for p in (tmp_path / "sparse" / "0").iterdir()) == [
        "cameras.txt", "frames.txt", "images.txt", "points3D.txt", "rigs.txt"]
    assert section["images"] == len(KEYFRAMES) and section["model"] == "sparse/0"
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse" / "0"))
    for image_id in rec.reg_image_ids():
        k = _frame(rec.images[image_id])
        centre = rec.images[image_id].projection_center()
        np.testing.assert_allclose(refined.poses_c2w[k, :3], centre, atol=1e-9)
        np.testing.assert_allclose(refined.keyframe_poses_c2w[list(KEYFRAMES).index(k), :3], centre, atol=1e-9)
    others = np.setdiff1d(np.arange(N_FRAMES), KEYFRAMES)
    np.testing.assert_array_equal(refined.poses_c2w[others], result.poses_c2w[others])


def test_dense_maps_in_colmaps_layout(tmp_path):
    """``W&H&C&`` then float32 planes, each row-major (COLMAP's read_write_dense.py writes
    ``np.transpose(a, (1, 0, 2)).reshape(-1, order="F")``, the same bytes)."""
    depth = np.arange(6, dtype=np.float32).reshape(2, 3)
    colmap.write_array(tmp_path / "d.bin", depth)
    assert (tmp_path / "d.bin").read_bytes() == b"3&2&1&" + np.transpose(depth, (1, 0)).reshape(
        -1, order="F").astype("<f4").tobytes()
    normals = np.random.default_rng(0).normal(size=(4, 5, 3)).astype(np.float32)
    colmap.write_array(tmp_path / "n.bin", normals)
    assert (tmp_path / "n.bin").read_bytes()[:6] == b"5&4&3&"
    assert (tmp_path / "n.bin").read_bytes()[6:] == np.transpose(normals, (1, 0, 2)).reshape(
        -1, order="F").astype("<f4").tobytes()
    np.testing.assert_array_equal(colmap.read_array(tmp_path / "n.bin"), normals)
    np.testing.assert_array_equal(colmap.read_array(tmp_path / "d.bin"), depth)


def test_export_depth_follows_the_rays():
    """Working depth resampled to export images twice the size: each export pixel takes the
    working pixel its ray falls in."""
    from lgu_recon.io.export import ExportView
    from lgu_recon.recon.dense_workspace import export_depth

    working = np.array([10.0, 10.0, 1.5, 1.5])  # 4x4 working images
    view = ExportView((8, 8), np.array([20.0, 20.0, 3.5, 3.5]), 1.0, None)
    depth = np.arange(16, dtype=np.float32).reshape(4, 4) + 1
    full = export_depth(depth, working, view)
    np.testing.assert_array_equal(full, np.repeat(np.repeat(depth, 2, 0), 2, 1))


def _blank_wall(options: SparseOptions, refine_focal: bool = False):
    """Three poses and no track (a blank wall) through :func:`refine`; returns the poses and the
    model."""
    from lgu_recon.recon.sparse_model import refine

    poses = np.zeros((3, 7))
    poses[:, 6], poses[:, 0] = 1.0, [0.0, 0.1, 0.2]
    return poses, refine(colmap.Observations.empty(), np.zeros((0, 3), np.uint8), poses,
                         np.array([100.0, 100.0, 49.5, 49.5]), (100, 100),
                         ["a.png", "b.png", "c.png"], options, refine_focal)


def test_no_tracks_gives_a_model_of_poses_alone():
    """Nothing to triangulate (a blank wall): the model holds the poses unchanged, the report
    says why nothing was adjusted and warns about every image."""
    poses, model = _blank_wall(SparseOptions())
    np.testing.assert_allclose(model.poses_c2w, poses, atol=1e-12)
    report, warnings = model_report(model)
    assert report["points3D"] == 0 and report["mean_reprojection_error_px"] is None
    assert "no track" in report["bundle_adjustment"]["skipped"]
    assert len(warnings) == 1 and "3 images have under 50" in warnings[0]


def test_asked_refinement_that_could_not_run_is_said():
    """--intrinsics refine, but nothing to adjust: the report says the focal was not refined
    and a warning says why, instead of reporting a refinement that never ran."""
    _, model = _blank_wall(SparseOptions(), refine_focal=True)
    report, warnings = model_report(model)
    assert not report["intrinsics"]["refined"] and report["intrinsics"]["focal_change"] == 0.0
    assert any("focal length was not refined" in w for w in warnings)
