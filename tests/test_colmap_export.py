"""The COLMAP export: what pycolmap and COLMAP's own CLI read back from ``OUT/``."""

import filecmp
import logging
import re
import shutil
import subprocess

import numpy as np
import pycolmap
import pytest
import torch

from lgu_recon import synthetic as syn
from lgu_recon.geometry import se3
from lgu_recon.io import colmap
from lgu_recon.config.options import MapsOptions
from lgu_recon.recon.maps import build_maps
from helpers.oracle import ground_truth_inputs
from helpers.limits import HANG_TIMEOUT_S  # COLMAP's tools take under 10 s here

N_FRAMES, SIZE = 12, (120, 160)
KEYFRAMES = np.arange(0, N_FRAMES, 3)
COLMAP = shutil.which("colmap")
needs_colmap = pytest.mark.skipif(
    COLMAP is None, reason="COLMAP CLI not installed (apt-get install colmap); skipping the check "
    "that COLMAP's own tools read the model")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    scene = syn.render_sequence(n_frames=N_FRAMES, size=SIZE, seed=1)
    result, seq = ground_truth_inputs(scene, KEYFRAMES, metric=True)
    out = tmp_path_factory.mktemp("workspace")
    report = build_maps(result, seq, MapsOptions(mesh=False), out, logging.getLogger("test"))
    return out, report, scene, seq


def _model(out):
    return pycolmap.Reconstruction(str(out / "sparse" / "0"))


def test_model_holds_every_frame_with_its_pose(workspace):
    out, report, scene, _ = workspace
    rec = _model(out)
    assert rec.num_reg_images() == N_FRAMES == report["colmap"]["registered_images"]
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.height, cam.width) == SIZE
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        k = int(image.name.split(".")[0])
        assert (out / "images" / image.name).is_file()
        world_from_cam = image.cam_from_world().inverse().matrix()
        np.testing.assert_allclose(world_from_cam, scene.c2w_matrices()[k][:3], atol=1e-9)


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
        k = int(image.name.split(".")[0])
        hit = syn.backproject(scene.depths[k], scene.c2w_matrices()[k], scene.intrinsics)[rows, cols]
        uv = np.stack([image.project_point(p) for p in hit.reshape(-1, 3)])
        want = np.stack([cols, rows], -1).reshape(-1, 2) + 0.5
        np.testing.assert_allclose(uv, want, atol=1e-12)  # px; measured 5.7e-14 (float64 rounding)


def test_every_image_observes_points_with_long_tracks(workspace):
    out, report, _, _ = workspace
    rec = _model(out)
    per_image = [rec.images[i].num_points3D for i in rec.reg_image_ids()]
    assert min(per_image) >= 8800  # measured 13165
    assert rec.compute_mean_track_length() >= 7.4  # measured 11.04
    assert report["colmap"]["points3D"] == rec.num_points3D()


def test_points_lie_on_the_true_surface_and_are_observed_where_the_renderer_sees_them(workspace):
    """Measured against the synthetic room itself: every Point3D is on a true surface, and every
    observation of it is the renderer's pixel position of that point (plus COLMAP's half pixel)."""
    out, report, scene, _ = workspace
    rec = _model(out)
    ids = list(rec.points3D.keys())
    xyz = np.stack([rec.points3D[i].xyz for i in ids])
    off_surface = syn.surface_distance(scene.scene, xyz)
    # exact depth in float32: measured median 7.7e-8 m, 99th percentile 6.1e-7 m (the last
    # percent are points on silhouettes, up to 1.2 cm)
    assert np.median(off_surface) < 1.1e-7 and np.percentile(off_surface, 99) < 9e-7, \
        (np.median(off_surface), np.percentile(off_surface, 99))
    T = scene.c2w_matrices()
    errors = []
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        k = int(image.name.split(".")[0])
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        uv = np.stack([o[0] for o in obs])
        true_uv, z = syn.project(np.stack([o[1] for o in obs]), T[k], scene.intrinsics)
        assert (z > 0).all()
        errors.append(np.linalg.norm(uv - 0.5 - true_uv, axis=1))
    errors = np.concatenate(errors)
    assert len(errors) == report["colmap"]["observations"]
    assert errors.max() < 7.5e-6, errors.max()  # px; measured 5.1e-6 (float32 projection)


def test_observations_follow_visibility(workspace):
    out, _, scene, _ = workspace
    rec = _model(out)
    T = scene.c2w_matrices()
    image_id = rec.reg_image_ids()[4]
    k = int(rec.images[image_id].name.split(".")[0])
    observed = {e.point3D_id for e in rec.images[image_id].points2D if e.has_point3D()}
    ids = np.array(list(rec.points3D.keys()))
    xyz = np.stack([rec.points3D[i].xyz for i in ids])
    uv, z = syn.project(xyz, T[k], scene.intrinsics)
    inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < SIZE[1] - 0.5) & \
        (uv[:, 1] >= -0.5) & (uv[:, 1] < SIZE[0] - 0.5)
    col, row = np.clip(np.rint(uv), 0, [SIZE[1] - 1, SIZE[0] - 1]).T.astype(int)
    visible = inside & (np.abs(scene.depths[k][row, col] - z) < 0.03 * z)
    seen = np.isin(ids, list(observed))
    assert seen.sum() > 11300  # measured 16937
    assert not (seen & ~inside).any()  # never observed outside the image or behind the camera
    assert (seen & ~visible).mean() < 0.0057  # nor behind a true surface; measured 0.0038
    assert (visible & ~seen).sum() < 0.0012 * visible.sum()  # measured 0.00077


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


def test_observe_on_a_known_configuration():
    # a wall at z = 2 seen by a keyframe at the origin and a frame 0.5 m to the right;
    # point A on the wall, point B behind it (occluded), point C outside the frame
    intr = torch.tensor([50.0, 50.0, 29.5, 19.5], dtype=torch.float64)
    kf_w2c = se3.identity((1,), dtype=torch.float64)
    c2w = se3.identity((2,), dtype=torch.float64)
    c2w[1, 0] = 0.5
    depth = torch.full((1, 40, 60), 2.0, dtype=torch.float64)
    points = torch.tensor([[0.1, 0.0, 2.0], [0.1, 0.0, 3.0], [-1.3, 0.0, 2.0]], dtype=torch.float64)
    obs = colmap.observe(points, se3.inv(c2w), intr, (40, 60), kf_w2c, depth, np.array([0, 0]))
    assert sorted(zip(obs.point.tolist(), obs.image.tolist())) == [(0, 0), (0, 1)]
    np.testing.assert_allclose(obs.uv[obs.image == 1][0], [50 * (0.1 - 0.5) / 2 + 29.5, 19.5])
    kept, renumbered = colmap.keep_tracks(obs, 3, min_track=2)
    assert kept.tolist() == [0] and renumbered.point.tolist() == [0, 0]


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
    assert stats["Points"] == report["colmap"]["points3D"]
    assert stats["Observations"] == report["colmap"]["observations"]
    track = report["colmap"]["mean_track_length"]
    assert stats["Mean track length"] == pytest.approx(track, rel=1e-5)
    error = float(re.search(r"Mean reprojection error:\s*([0-9.e+-]+)px", text).group(1))
    assert error < 3e-6  # px; measured 2e-6 (the float32 rounding of the observations)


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
