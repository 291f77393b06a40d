"""Ray casting the synthetic room into frames, and whole sequences written like a dataset."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .scene import (DEPTH_SCALE, FLOOR_Y, Scene, camera_path, intrinsics_for, make_scene,
                    matrix_to_pose, pose_to_matrix)

_Z_NEAR = 0.05
_EDGE_TOL = 1e-6


@dataclass
class SyntheticSequence:
    """A rendered sequence with its ground truth.

    Attributes:
        images: ``(N, H, W, 3)`` uint8 RGB.
        depths: ``(N, H, W)`` float32 camera-frame z in metres, > 0 everywhere (the room is closed).
        poses_c2w: ``(N, 7)`` float64 camera-to-world ``[tx ty tz qx qy qz qw]``, ``qw >= 0``.
        timestamps: ``(N,)`` float64 seconds.
        intrinsics: ``(4,)`` float64 ``[fx fy cx cy]``.
        scene: the rendered scene (for surface samples and distances).
        dist: the lens's distortion, OpenCV order ``k1 k2 [p1 p2]`` (empty: a pinhole).
    """

    images: np.ndarray
    depths: np.ndarray
    poses_c2w: np.ndarray
    timestamps: np.ndarray
    intrinsics: np.ndarray
    scene: Scene
    dist: tuple[float, ...] = ()

    def c2w_matrices(self) -> np.ndarray:
        """Camera-to-world matrices ``(N, 4, 4)`` float64."""
        return pose_to_matrix(self.poses_c2w)



def _clip_near(poly: np.ndarray, z_near: float) -> np.ndarray:
    """Clip a convex camera-frame polygon ``(n, 3)`` to ``z >= z_near`` -> ``(m, 3)``, m >= 0."""
    out = []
    for p, q in zip(poly, np.roll(poly, -1, axis=0)):
        if p[2] >= z_near:
            out.append(p)
        if (p[2] >= z_near) != (q[2] >= z_near):
            out.append(p + (z_near - p[2]) / (q[2] - p[2]) * (q - p))
    return np.array(out).reshape(-1, 3)


def _cast(origins: np.ndarray, edges_u: np.ndarray, edges_v: np.ndarray,
          xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest rectangle hit along the camera rays ``(xs[c], ys[r], 1)`` from the camera centre.

    Args:
        origins, edges_u, edges_v: ``(K, 3)`` rectangles in the camera frame.
        xs: ``(Wr,)`` increasing normalised x of the ray columns; ys: ``(Hr,)`` of the rows.

    Returns:
        ``t (Hr, Wr)`` float64 hit depth (camera z; inf: no hit), ``idx (Hr, Wr)`` int64 rectangle
        (-1: none), ``a, b (Hr, Wr)`` float64 texture coordinates in [0, 1].
    """
    shape = (len(ys), len(xs))
    t_best, idx = np.full(shape, np.inf), np.full(shape, -1, np.int64)
    a_best, b_best = np.zeros(shape), np.zeros(shape)
    for k, (o, eu, ev) in enumerate(zip(origins, edges_u, edges_v)):
        poly = _clip_near(np.stack([o, o + eu, o + eu + ev, o + ev]), _Z_NEAR)
        if len(poly) == 0:
            continue
        px, py = poly[:, 0] / poly[:, 2], poly[:, 1] / poly[:, 2]
        c0 = max(np.searchsorted(xs, px.min()) - 1, 0)
        c1 = min(np.searchsorted(xs, px.max()) + 1, len(xs))
        r0 = max(np.searchsorted(ys, py.min()) - 1, 0)
        r1 = min(np.searchsorted(ys, py.max()) + 1, len(ys))
        if c0 >= c1 or r0 >= r1:
            continue
        x, y = xs[None, c0:c1], ys[r0:r1, None]
        n = np.cross(eu, ev)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (o @ n) / (n[0] * x + n[1] * y + n[2])
            a = (t * (eu[0] * x + eu[1] * y + eu[2]) - o @ eu) / (eu @ eu)
            b = (t * (ev[0] * x + ev[1] * y + ev[2]) - o @ ev) / (ev @ ev)
            hit = ((t > _Z_NEAR) & (t < t_best[r0:r1, c0:c1])
                   & (a >= -_EDGE_TOL) & (a <= 1 + _EDGE_TOL)
                   & (b >= -_EDGE_TOL) & (b <= 1 + _EDGE_TOL))
        t_best[r0:r1, c0:c1][hit] = t[hit]
        idx[r0:r1, c0:c1][hit] = k
        a_best[r0:r1, c0:c1][hit] = a[hit]
        b_best[r0:r1, c0:c1][hit] = b[hit]
    return t_best, idx, np.clip(a_best, 0.0, 1.0), np.clip(b_best, 0.0, 1.0)


def _bilinear(scene: Scene, key: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear texture samples ``(M, 3)`` float32.

    ``key (M,)`` int32 picks the mip level ``rect * L + level``; ``a, b (M,)`` float32 are texture
    coordinates in [0, 1], clamped to the outermost texel centres.
    """
    rows = np.take(scene.mip_shape[..., 0].reshape(-1).astype(np.float32), key)
    cols = np.take(scene.mip_shape[..., 1].reshape(-1).astype(np.float32), key)
    x = np.minimum(np.maximum(a * cols - 0.5, 0.0), cols - 1.0)
    y = np.minimum(np.maximum(b * rows - 0.5, 0.0), rows - 1.0)
    x0, y0 = np.minimum(x, cols - 2.0).astype(np.int32), np.minimum(y, rows - 2.0).astype(np.int32)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    stride = cols.astype(np.int32)
    top = np.take(scene.mip_offset.reshape(-1).astype(np.int32), key) + y0 * stride + x0
    t00, t01 = np.take(scene.atlas, top, axis=0), np.take(scene.atlas, top + 1, axis=0)
    t10 = np.take(scene.atlas, top + stride, axis=0)
    t11 = np.take(scene.atlas, top + stride + 1, axis=0)
    t00 += (t01 - t00) * fx
    t10 += (t11 - t10) * fx
    t00 += (t10 - t00) * fy
    return t00


def _texture_lookup(scene: Scene, idx: np.ndarray, a: np.ndarray, b: np.ndarray,
                    lod: np.ndarray) -> np.ndarray:
    """Trilinear texture samples ``(M, 3)`` float32 of rectangles ``idx (M,)`` at ``a, b, lod``."""
    n_levels = scene.mip_offset.shape[1]
    a, b = a.astype(np.float32), b.astype(np.float32)
    lod = np.clip(lod, 0.0, n_levels - 1).astype(np.float32)
    level0 = lod.astype(np.int32)
    frac = lod - level0
    key = idx.astype(np.int32) * n_levels + level0
    out = _bilinear(scene, key, a, b) * (1.0 - frac)[:, None]
    up = frac > 0
    out[up] += _bilinear(scene, key[up] + 1, a[up], b[up]) * frac[up, None]
    return out


def render(scene: Scene, c2w: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
           supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Ray cast one frame.

    Args:
        scene: from :func:`make_scene`.
        c2w: ``(4, 4)`` camera-to-world pose.
        intrinsics: ``(4,)`` ``[fx fy cx cy]``.
        size: ``(H, W)``.
        supersample: ``s``; each pixel averages an ``s x s`` grid of rays.

    Returns:
        ``image (H, W, 3)`` uint8 RGB and ``depth (H, W)`` float32 metres: the camera z of the hit
        of the ray through the pixel centre (0 where a ray hits nothing, i.e. outside the room).
    """
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    h, w = size
    c2w = np.asarray(c2w, np.float64)
    rot, centre = c2w[:3, :3], c2w[:3, 3]
    origins = (scene.origins - centre) @ rot
    edges_u, edges_v = scene.edges_u @ rot, scene.edges_v @ rot
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    xs = ((np.arange(w)[:, None] + offsets).reshape(-1) - cx) / fx
    ys = ((np.arange(h)[:, None] + offsets).reshape(-1) - cy) / fy
    t, idx, a, b = _cast(origins, edges_u, edges_v, xs, ys)

    hit = idx >= 0
    k = idx[hit]
    x, y = np.broadcast_to(xs[None, :], t.shape)[hit], np.broadcast_to(ys[:, None], t.shape)[hit]
    normals = np.cross(edges_u, edges_v)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    n = np.take(normals, k, axis=0)
    cos = np.abs(n[:, 0] * x + n[:, 1] * y + n[:, 2]) / np.sqrt(x * x + y * y + 1.0)
    # texels per sample: the geometric mean of the footprint's axes z / f and z / (f cos)
    footprint = t[hit] / (fx * supersample * scene.texel_size) / np.sqrt(np.maximum(cos, 0.05))
    colour = np.zeros((*t.shape, 3), np.float32)
    colour[hit] = _texture_lookup(scene, k, a[hit], b[hit], np.log2(np.maximum(footprint, 1.0)))
    image = colour.reshape(h, supersample, w, supersample, 3).mean((1, 3))

    if supersample == 1:
        depth = t
    else:
        centre_xs, centre_ys = (np.arange(w) - cx) / fx, (np.arange(h) - cy) / fy
        depth = _cast(origins, edges_u, edges_v, centre_xs, centre_ys)[0]
    depth = np.where(np.isfinite(depth), depth, 0.0)
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), depth.astype(np.float32)


def distorted_rays(intrinsics: np.ndarray, size: tuple[int, int],
                   dist: tuple[float, ...]) -> np.ndarray:
    """``(H, W, 2)`` float64 normalised coordinates ``(x, y)`` of the ray that a lens with OpenCV
    distortion ``dist`` images at each pixel centre of an ``(H, W)`` image: the distortion
    ``x_d = x (1 + k1 r^2 + k2 r^4) + ...`` inverted (``cv2.undistortPoints``, to 1e-12)."""
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    camera = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    coeffs = np.array((tuple(dist) + (0.0,) * 4)[:max(4, len(dist))], np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rays = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), camera, coeffs,
                               criteria=criteria)
    return rays.reshape(h, w, 2)


def render_distorted(scene: Scene, c2w: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int],
                     dist: tuple[float, ...], supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render` through a lens with OpenCV distortion ``dist``: a pinhole frame of the same
    focal length, wide enough for every pixel's ray (:func:`distorted_rays`), is rendered and then
    sampled at those rays (bilinear colour; depth, the camera z, from the nearest pinhole pixel)."""
    fx, fy = float(intrinsics[0]), float(intrinsics[1])
    rays = distorted_rays(intrinsics, size, dist)
    lo, hi = rays.reshape(-1, 2).min(0), rays.reshape(-1, 2).max(0)
    margin = 2.0  # pinhole pixels beyond the outermost ray
    ccx, ccy = margin - lo[0] * fx, margin - lo[1] * fy
    wide = (int(np.ceil((hi[1] - lo[1]) * fy + 2 * margin)) + 1,
            int(np.ceil((hi[0] - lo[0]) * fx + 2 * margin)) + 1)
    image, depth = render(scene, c2w, np.array([fx, fy, ccx, ccy]), wide, supersample)
    map_x = (rays[..., 0] * fx + ccx).astype(np.float32)
    map_y = (rays[..., 1] * fy + ccy).astype(np.float32)
    colour = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR)
    return colour, cv2.remap(depth, map_x, map_y, cv2.INTER_NEAREST)


def render_sequence(n_frames: int = 60, size: tuple[int, int] = (240, 320), hfov_deg: float = 60.0,
                    path: str = "walk", seed: int = 0, fps: float = 30.0,
                    supersample: int = 2, dist: tuple[float, ...] = ()) -> SyntheticSequence:
    """Render ``n_frames`` of :func:`camera_path` ``path`` through :func:`make_scene` ``seed``,
    through a lens with OpenCV distortion ``dist`` (:func:`render_distorted`) where given.

    Intrinsics from :func:`intrinsics_for` ``(size, hfov_deg)`` (the field of view is that of the
    pinhole; distortion changes it); timestamps ``i / fps``.
    """
    scene = make_scene(seed)
    c2w = camera_path(n_frames, path, seed)
    intrinsics = intrinsics_for(size, hfov_deg)
    if any(dist):
        frames = [render_distorted(scene, T, intrinsics, size, dist, supersample) for T in c2w]
    else:
        frames = [render(scene, T, intrinsics, size, supersample) for T in c2w]
    return SyntheticSequence(
        images=np.stack([f[0] for f in frames]),
        depths=np.stack([f[1] for f in frames]),
        poses_c2w=matrix_to_pose(c2w),
        timestamps=np.arange(n_frames) / fps,
        intrinsics=intrinsics,
        scene=scene,
        dist=tuple(float(k) for k in dist) if any(dist) else (),
    )


def write_tum_folder(seq: SyntheticSequence, out_dir: Path, depth: bool = True) -> None:
    """Write ``seq`` as a TUM-style folder (the layout of the datasets the project reads).

    Files: ``rgb/NNNNNN.png``, ``rgb.txt`` (``timestamp rgb/NNNNNN.png``), ``calib.txt``
    (``fx fy cx cy``, then ``k1 k2 p1 p2`` for a distorting lens), ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world)
    and, with ``depth``, ``depth/NNNNNN.png`` (uint16, metres * 5000, 0 = invalid or beyond
    13.1 m) with ``depth.txt`` (``timestamp depth/NNNNNN.png``).
    """
    out_dir = Path(out_dir)
    (out_dir / "rgb").mkdir(parents=True, exist_ok=True)
    names = [f"{i:06d}.png" for i in range(len(seq.images))]
    stamps = [f"{t:.6f}" for t in seq.timestamps]
    for name, image in zip(names, seq.images):
        cv2.imwrite(str(out_dir / "rgb" / name), image[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    lines = ["# timestamp filename"] + [f"{t} rgb/{n}" for t, n in zip(stamps, names)]
    (out_dir / "rgb.txt").write_text("\n".join(lines) + "\n")
    calib = list(seq.intrinsics) + ((list(seq.dist) + [0.0] * 4)[:4] if seq.dist else [])
    (out_dir / "calib.txt").write_text(" ".join(f"{v:.6f}" for v in calib) + "\n")
    lines = [
        "# lgu-recon synthetic room, camera-to-world, metres, world y down (floor at y = "
        f"{FLOOR_Y}), timestamp = frame / fps",
        "# timestamp tx ty tz qx qy qz qw",
    ] + [f"{t} " + " ".join(f"{v:.9f}" for v in p) for t, p in zip(stamps, seq.poses_c2w)]
    (out_dir / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    if not depth:
        return
    (out_dir / "depth").mkdir(exist_ok=True)
    for name, d in zip(names, seq.depths):
        value = np.rint(d.astype(np.float64) * DEPTH_SCALE)
        stored = np.where(value <= 65535, value, 0).astype(np.uint16)
        cv2.imwrite(str(out_dir / "depth" / name), stored, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    lines = ["# timestamp filename"] + [f"{t} depth/{n}" for t, n in zip(stamps, names)]
    (out_dir / "depth.txt").write_text("\n".join(lines) + "\n")
