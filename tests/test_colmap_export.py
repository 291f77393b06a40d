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
    out, report, scene, seq = workspace
    rec = _model(out)
    assert rec.num_reg_images() == N_FRAMES == report["colmap"]["registered_images"]
    cam = rec.cameras[1]
    assert cam.model_name == "PINHOLE" and (cam.height, cam.width) == SIZE
    fx, fy, cx, cy = seq.intrinsics
    np.testing.assert_allclose(cam.params, [fx, fy, cx + 0.5, cy + 0.5])
    for image_id in rec.reg_image_ids():
        image = rec.images[image_id]
        k = int(image.name.split(".")[0])
        assert (out / "images" / image.name).is_file()
        world_from_cam = image.cam_from_world().inverse().matrix()
        np.testing.assert_allclose(world_from_cam, scene.c2w_matrices()[k][:3], atol=1e-9)


def test_every_image_observes_points_and_reprojects_under_a_pixel(workspace):
    out, report, _, _ = workspace
    rec = _model(out)
    per_image = [rec.images[i].num_points3D for i in rec.reg_image_ids()]
    assert min(per_image) >= 200
    assert rec.compute_mean_reprojection_error() < 1.0
    assert rec.compute_mean_track_length() >= 3
    assert report["colmap"]["points3D"] == rec.num_points3D()
    # the stored 2D points are where COLMAP projects the 3D points
    image = rec.images[rec.reg_image_ids()[5]]
    for p2d in image.points2D[:50]:
        if p2d.has_point3D():
            xyz = rec.points3D[p2d.point3D_id].xyz
            np.testing.assert_allclose(image.project_point(xyz), p2d.xy, atol=1e-3)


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
    assert seen.sum() > 200
    assert not (seen & ~inside).any()  # never observed outside the image or behind the camera
    assert (seen & ~visible).mean() < 0.01  # nor behind a true surface
    assert (visible & ~seen).sum() < 0.2 * visible.sum()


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
                         capture_output=True, text=True, timeout=120)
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
    assert error < 1.0


@needs_colmap
def test_colmap_image_undistorter_prepares_a_dense_workspace(workspace, tmp_path):
    out, _, _, _ = workspace
    dense = tmp_path / "dense"
    run = subprocess.run([COLMAP, "image_undistorter", "--image_path", str(out / "images"),
                          "--input_path", str(out / "sparse" / "0"), "--output_path", str(dense)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert len(list((dense / "images").iterdir())) == N_FRAMES
    assert (dense / "sparse" / "cameras.bin").is_file()
    assert (dense / "stereo" / "patch-match.cfg").is_file()
    undistorted = pycolmap.Reconstruction(str(dense / "sparse"))
    assert undistorted.num_reg_images() == N_FRAMES
    assert undistorted.cameras[1].model_name == "PINHOLE"
