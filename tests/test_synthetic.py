"""The synthetic room: geometric and photometric consistency, trackability, the TUM folder."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lgu_recon import synthetic as syn

SIZE = (240, 320)


@pytest.fixture(scope="module")
def seq() -> syn.SyntheticSequence:
    return syn.render_sequence(n_frames=6, size=SIZE, seed=0)


def _away_from_depth_edges(depth: np.ndarray, ratio: float = 1.05) -> np.ndarray:
    """``(H, W)`` bool: 3x3 max/min depth below ``ratio`` (no colours mixed across an edge)."""
    kernel = np.ones((3, 3), np.uint8)
    return cv2.dilate(depth, kernel) < ratio * cv2.erode(depth, kernel)


def _warp(image: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``image (H, W, C)`` sampled bilinearly at ``pixel + flow (H, W, 2)``, float32."""
    h, w = flow.shape[:2]
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return cv2.remap(image.astype(np.float32), u + flow[..., 0], v + flow[..., 1], cv2.INTER_LINEAR)


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def test_sequence_arrays(seq):
    n = 6
    assert seq.images.shape == (n, *SIZE, 3) and seq.images.dtype == np.uint8
    assert seq.depths.shape == (n, *SIZE) and seq.depths.dtype == np.float32
    assert seq.poses_c2w.shape == (n, 7) and seq.poses_c2w.dtype == np.float64
    np.testing.assert_allclose(seq.timestamps, np.arange(n) / 30.0)
    fx, fy, cx, cy = seq.intrinsics
    assert fx == fy and (cx, cy) == (159.5, 119.5)
    np.testing.assert_allclose(2.0 * np.degrees(np.arctan(160.0 / fx)), 60.0)


def test_depth_positive_and_in_range(seq):
    assert seq.depths.min() > 1.4
    assert seq.depths.max() < 10.0
    assert np.percentile(seq.depths, 95) > 4.0


def test_poses_are_valid(seq):
    quats = seq.poses_c2w[:, 3:]
    # measured 1.1e-16, 2.2e-16, 5.6e-16 and 5.6e-16: float rounding
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, rtol=0, atol=1e-12)
    assert (quats[:, 3] >= 0).all()
    T = syn.camera_path(6, "walk", seed=0)
    np.testing.assert_allclose(seq.c2w_matrices(), T, rtol=0, atol=1e-12)
    rot = T[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.tile(np.eye(3), (6, 1, 1)),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, rtol=0, atol=1e-12)


def test_walk_motion_per_frame_in_range():
    T = syn.camera_path(syn.WALK_PERIOD + 1, "walk", seed=0)
    step = np.linalg.inv(T[:-1]) @ T[1:]
    translation = np.linalg.norm(step[:, :3, 3], axis=1)
    cos_angle = (np.trace(step[:, :3, :3], axis1=1, axis2=2) - 1.0) / 2.0
    angle = np.degrees(np.arccos(np.clip(cos_angle, -1.0, 1.0)))
    assert translation.min() > 0.08 and translation.max() < 0.11
    assert angle.max() < 1.5
    np.testing.assert_allclose(T[0], T[-1], rtol=0, atol=1e-12)  # one closed loop: measured 2.7e-16
    centres = T[:, :3, 3]
    assert (np.abs(centres[:, 0]) < syn.ROOM_X[1] - 1.5).all()


def test_image_motion_per_frame_in_range(seq):
    T = seq.c2w_matrices()
    for i in range(len(T) - 1):
        depth_i, depth_j = seq.depths[i], seq.depths[i + 1]
        flow, valid = syn.ground_truth_flow(depth_i, depth_j, T[i], T[i + 1], seq.intrinsics)
        assert valid.mean() > 0.89  # measured 0.926 to 0.933: invalid 0.074 at most
        assert 3.0 < np.median(np.linalg.norm(flow[valid], axis=1)) < 12.0


def test_static_and_pan_paths(seq):
    static = syn.camera_path(5, "static", seed=3)
    assert (static == static[0]).all()
    np.testing.assert_allclose(static[0], syn.camera_path(1, "walk", seed=3)[0])
    frames = [syn.render(seq.scene, T, seq.intrinsics, SIZE) for T in static[:2]]
    assert (frames[0][0] == frames[1][0]).all() and (frames[0][1] == frames[1][1]).all()
    pan = syn.camera_path(20, "pan", seed=0)
    assert (pan[:, :3, 3] == 0).all()
    assert not np.allclose(pan[0, :3, :3], pan[10, :3, :3])
    with pytest.raises(ValueError, match="unknown camera path"):
        syn.camera_path(3, "orbit")


def test_supersampling_changes_colour_not_depth(seq):
    T = seq.c2w_matrices()[3]
    for s, bound in ((1, 7.5), (3, 1.5)):  # median measured 5.0 (s = 1) and 1.0 (s = 3)
        image, depth = syn.render(seq.scene, T, seq.intrinsics, SIZE, supersample=s)
        np.testing.assert_array_equal(depth, seq.depths[3])
        diff = np.abs(image.astype(np.float32) - seq.images[3])
        assert 0.0 < np.median(diff) < bound


def test_depth_lies_on_scene_rectangles(seq):
    T = seq.c2w_matrices()
    for i in (0, 5):
        points = syn.backproject(seq.depths[i], T[i], seq.intrinsics).reshape(-1, 3)
        # measured 2.0e-6 (frame 0) and 5.0e-7 (frame 5): float32 rounding of the depth
        assert syn.surface_distance(seq.scene, points).max() < 1e-5


def test_projection_round_trip(seq):
    T = seq.c2w_matrices()[2]
    points = syn.backproject(seq.depths[2], T, seq.intrinsics)
    uv, z = syn.project(points, T, seq.intrinsics)
    v, u = np.mgrid[0:SIZE[0], 0:SIZE[1]]
    # measured 1.1e-13 px and 6.1e-16 relative: float rounding
    np.testing.assert_allclose(uv, np.stack([u, v], -1), rtol=0, atol=1e-11)
    np.testing.assert_allclose(z, seq.depths[2], rtol=1e-12)


@pytest.mark.parametrize("i, j", [(0, 1), (1, 0), (0, 4)])
def test_photometric_consistency(seq, i, j):
    T = seq.c2w_matrices()
    flow, valid = syn.ground_truth_flow(seq.depths[i], seq.depths[j], T[i], T[j], seq.intrinsics)
    mask = valid & _away_from_depth_edges(seq.depths[i])
    # measured over the three pairs: mask 0.771 to 0.917, median 3.55 to 3.72, 90th percentile
    # 9.83 to 10.14, shifted / unshifted median 8.17 to 8.66
    assert mask.mean() > 0.7
    diff = np.abs(_warp(seq.images[j], flow) - seq.images[i]).mean(-1)[mask]
    assert np.median(diff) < 5.0
    assert np.percentile(diff, 90) < 15.0
    # the check has power: a 2 px error in the flow breaks it
    shifted = np.abs(_warp(seq.images[j], flow + 2.0) - seq.images[i]).mean(-1)[mask]
    assert np.median(shifted) > 5.5 * np.median(diff)


def test_occluded_pixels_are_invalid(seq):
    T = seq.c2w_matrices()
    flow, valid = syn.ground_truth_flow(seq.depths[0], seq.depths[4], T[0], T[4], seq.intrinsics)
    points = syn.backproject(seq.depths[0], T[0], seq.intrinsics)
    uv, z = syn.project(points, T[4], seq.intrinsics)
    pixels = np.stack(np.meshgrid(np.arange(SIZE[1]), np.arange(SIZE[0])), -1)
    np.testing.assert_allclose(flow, uv - pixels, rtol=0, atol=5e-6)  # measured 1.9e-6, float32 flow
    inside = (uv >= 0).all(-1) & (uv <= (SIZE[1] - 1, SIZE[0] - 1)).all(-1)
    occluded = inside & ~valid
    # boxes hide parts of the room as the camera moves: measured 0.0441
    assert 0.030 < occluded.mean() < 0.066
    col, row = np.rint(uv[occluded]).T.astype(int)
    in_front = seq.depths[4][row, col] < 0.99 * z[occluded]
    assert in_front.mean() > 0.6  # the rest lands on a depth edge in frame 4: measured 0.712


def test_texture_is_rich_everywhere(seq):
    for image in seq.images:
        gray = _gray(image).astype(np.float32)
        grad = np.hypot(cv2.Sobel(gray, cv2.CV_32F, 1, 0), cv2.Sobel(gray, cv2.CV_32F, 0, 1)) / 8.0
        local = cv2.blur(grad, (5, 5))
        assert np.mean(local > 4.0) > 0.99
        assert np.median(local) > 10.0
        assert np.std(image[..., 0].astype(np.float32) - image[..., 1]) > 20.0  # colourful


@pytest.mark.parametrize("i, j", [(0, 1), (3, 5)])
def test_dis_optical_flow_matches_ground_truth(seq, i, j):
    T = seq.c2w_matrices()
    gt, valid = syn.ground_truth_flow(seq.depths[i], seq.depths[j], T[i], T[j], seq.intrinsics)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    flow = dis.calc(_gray(seq.images[i]), _gray(seq.images[j]), None)
    epe = np.linalg.norm(flow - gt, axis=-1)[valid]
    assert np.median(epe) < 0.22  # measured 0.122 (0, 1) and 0.147 (3, 5)
    # outliers measured 0.0116 (0, 1) and 0.0427 (3, 5): bounds 1.5x the outlier fraction
    assert np.mean(epe < 1.0) > {(0, 1): 0.982, (3, 5): 0.936}[i, j]


def test_sample_surface(seq):
    scene = seq.scene
    points = syn.sample_surface(scene, 20000, np.random.default_rng(0))
    assert points.shape == (20000, 3)
    assert syn.surface_distance(scene, points).max() < 1e-12  # measured 2.0e-15, float rounding
    lo = np.array([syn.ROOM_X[0], syn.CEILING_Y, syn.ROOM_Z[0]])
    hi = np.array([syn.ROOM_X[1], syn.FLOOR_Y, syn.ROOM_Z[1]])
    assert ((points >= lo - 1e-9) & (points <= hi + 1e-9)).all()
    floor_area = (syn.ROOM_X[1] - syn.ROOM_X[0]) * (syn.ROOM_Z[1] - syn.ROOM_Z[0])
    total_area = np.linalg.norm(np.cross(scene.edges_u, scene.edges_v), axis=1).sum()
    on_floor = np.abs(points[:, 1] - syn.FLOOR_Y) < 1e-9
    assert abs(on_floor.mean() - floor_area / total_area) < 0.0092  # measured 0.0062 (seeded)
    again = syn.sample_surface(scene, 20000, np.random.default_rng(0))
    np.testing.assert_array_equal(points, again)


def test_surface_distance_off_surface(seq):
    centre = np.array([[0.0, 0.0, 0.0]])
    expected = min(-syn.CEILING_Y, syn.FLOOR_Y, -syn.ROOM_Z[0], syn.ROOM_X[1])
    # measured 0, float rounding
    np.testing.assert_allclose(syn.surface_distance(seq.scene, centre), expected, rtol=0, atol=1e-12)


def test_seeds_are_deterministic(seq):
    again = syn.render_sequence(n_frames=2, size=SIZE, seed=0)
    np.testing.assert_array_equal(again.images, seq.images[:2])
    np.testing.assert_array_equal(again.depths, seq.depths[:2])
    np.testing.assert_array_equal(again.poses_c2w, seq.poses_c2w[:2])
    other = syn.render_sequence(n_frames=2, size=SIZE, seed=1)
    assert np.abs(other.images.astype(int) - seq.images[:2]).mean() > 20
    np.testing.assert_array_equal(other.poses_c2w[:, :3], seq.poses_c2w[:2, :3])  # same ellipse


def _data_lines(path) -> list[list[str]]:
    lines = path.read_text().splitlines()
    return [line.split() for line in lines if line and not line.startswith("#")]


def test_write_tum_folder_round_trip(seq, tmp_path):
    syn.write_tum_folder(seq, tmp_path)
    n = len(seq.images)
    names = ("rgb.txt", "depth.txt", "groundtruth.txt")
    rgb, depth, gt = (_data_lines(tmp_path / name) for name in names)
    assert len(rgb) == len(depth) == len(gt) == n
    stamps = [float(row[0]) for row in rgb]
    # measured 3.3e-7: the 6 decimals of the file (at most 5e-7)
    np.testing.assert_allclose(stamps, seq.timestamps, rtol=0, atol=5e-7)
    assert [float(row[0]) for row in depth] == stamps == [float(row[0]) for row in gt]
    assert [row[1] for row in rgb] == [f"rgb/{i:06d}.png" for i in range(n)]
    assert [row[1] for row in depth] == [f"depth/{i:06d}.png" for i in range(n)]
    # measured 4.8e-10: the 9 decimals of the file (at most 5e-10)
    np.testing.assert_allclose(np.array([row[1:] for row in gt], float), seq.poses_c2w, rtol=0,
                               atol=6e-10)
    calib = np.array((tmp_path / "calib.txt").read_text().split(), float)
    np.testing.assert_allclose(calib, seq.intrinsics, rtol=0, atol=3.2e-7)  # measured 2.1e-7
    for i in range(n):
        image = cv2.imread(str(tmp_path / rgb[i][1]), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(image, seq.images[i])
        stored = cv2.imread(str(tmp_path / depth[i][1]), cv2.IMREAD_UNCHANGED)
        assert stored.dtype == np.uint16 and stored.shape == SIZE
        # measured 1.0e-4: half the depth PNG's step of 1 / DEPTH_SCALE
        np.testing.assert_allclose(stored / syn.DEPTH_SCALE, seq.depths[i], rtol=0, atol=1.5e-4)


def test_write_tum_folder_without_depth(seq, tmp_path):
    syn.write_tum_folder(seq, tmp_path, depth=False)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["calib.txt", "groundtruth.txt", "rgb", "rgb.txt"]
    assert len(list((tmp_path / "rgb").glob("*.png"))) == len(seq.images)


def test_flying_pixels_lie_between_the_surfaces_of_an_edge(seq):
    depth = seq.depths[0]
    flying = syn.flying_pixels(depth, np.random.default_rng(0))
    changed = flying != depth
    lo = cv2.erode(depth, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(depth, np.ones((3, 3), np.uint8))
    edge = hi - lo > syn.sensor.EDGE_JUMP * lo
    assert changed.any() and not (changed & ~edge).any()  # only depth edges, and all of them moved
    assert changed.sum() == edge.sum()
    assert ((flying >= lo) & (flying <= hi))[edge].all()


def test_sensor_depth_noise_grows_with_depth(seq):
    """The deviation of the sensor's error is the model's at each depth (binned), and pixels seen
    at grazing incidence or beyond the range return nothing."""
    rng = np.random.default_rng(0)
    noise = syn.DepthNoise(range_max=6.0)
    depth = seq.depths[0]
    measured = syn.sensor_depth(depth, seq.intrinsics, rng, noise)
    cos = syn.incidence_cosine(depth, seq.intrinsics)
    grazing = cos < np.cos(np.radians(noise.grazing_deg))
    assert grazing.any() and (measured[grazing] == 0).all()
    assert (measured[depth > 6.0] == 0).all() and (depth > 6.0).any()
    kept = measured > 0
    assert kept.mean() > 0.5, kept.mean()
    err = (measured - depth)[kept]
    z = depth[kept]
    for lo, hi in ((2.9, 3.5), (4.0, 5.0), (5.0, 6.0)):
        band = (z >= lo) & (z < hi)
        ratio = err[band].std() / noise.sigma(z[band]).mean()
        assert abs(ratio - 1) < 0.05, (lo, hi, ratio)  # a few thousand samples per band


def test_incidence_cosine_of_a_fronto_parallel_and_a_slanted_plane():
    """A plane facing the camera and one tilted 60 degrees about the x axis: at every pixel the
    cosine between its ray (x, y, 1) and the plane's normal."""
    k = np.array([100.0, 100.0, 31.5, 23.5])
    u, v = np.meshgrid(np.arange(64.0), np.arange(48.0))
    x, y = (u - k[2]) / k[0], (v - k[3]) / k[1]
    ray_norm = np.sqrt(x * x + y * y + 1)
    flat = np.full((48, 64), 2.0)  # Z = 2, normal (0, 0, 1)
    np.testing.assert_allclose(syn.incidence_cosine(flat, k), 1 / ray_norm, rtol=1e-9)
    # Z - tan(60) Y = 2, normal (0, -sin 60, cos 60): along the ray (x, y, 1), z = 2 / (1 - y tan 60)
    t = np.radians(60.0)
    slanted = 2.0 / (1.0 - y * np.tan(t))
    expected = np.abs(np.cos(t) - y * np.sin(t)) / ray_norm
    np.testing.assert_allclose(syn.incidence_cosine(slanted, k), expected, rtol=1e-6)
