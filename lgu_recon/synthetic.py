"""Synthetic sequences with exact poses and depth: a textured room, ray cast in numpy.

The scene is a closed room (floor, ceiling, four walls) holding boxes, a pillar and two panels, all
made of planar rectangles with procedural textures (multi-scale noise, blobs, strokes and letters;
colourful, high contrast, nowhere flat or periodic), so that a dense optical-flow tracker sees a
sequence like a real one.  Frames are ray cast in numpy: a pinhole ray per sample, the nearest
rectangle hit, a mip-mapped (trilinear) texture lookup and ``s x s`` supersampling per pixel; the
depth of a pixel is that of the ray through its centre.

Conventions: intrinsics ``[fx fy cx cy]``, pixel centres at integer coordinates; camera frame x
right, y down, z forward; the world frame is y down as well (floor at ``y = FLOOR_Y``, ceiling at
``y = CEILING_Y``; the camera paths start at the origin looking roughly along +z); poses are
camera-to-world ``[tx ty tz qx qy qz qw]`` (Hamilton, scalar last, ``qw >= 0``); depth is the
camera-frame z in metres.

Use :func:`render_sequence` for frames plus ground truth and :func:`write_tum_folder` to store
them like the datasets the project reads; :func:`ground_truth_flow`, :func:`sample_surface` and
:func:`surface_distance` give references to measure tracking and reconstruction against.
"""

from __future__ import annotations

import math
import string
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from .geometry import projective

ROOM_X = (-3.2, 3.2)
"""Room extent along world x (metres): the left and right walls."""
ROOM_Z = (-2.0, 8.5)
"""Room extent along world z (metres): the back and far walls."""
CEILING_Y = -1.5
"""World y of the ceiling (y points down)."""
FLOOR_Y = 1.3
"""World y of the floor: the camera path runs at y ~ 0, 1.3 m above it."""

BOXES = (
    (-1.6, 4.6, 1.0, 0.8, 1.2),
    (0.4, 5.2, 0.8, 0.8, 0.7),
    (1.8, 6.6, 1.2, 1.0, 2.0),
    (2.3, 3.6, 0.4, 0.4, FLOOR_Y - CEILING_Y),
    (-0.6, 7.3, 1.4, 0.6, 1.6),
)
"""Boxes standing on the floor: ``(centre x, centre z, size x, size z, height)`` in metres.
A box as high as the room (the pillar) has no top face."""

PANELS = (
    ((-0.3, CEILING_Y + 0.25, 4.2), (1.4, 0.0, 0.0), (0.0, 0.75, 0.0)),
    ((ROOM_X[0] + 0.05, FLOOR_Y - 1.6, 1.4), (0.0, 0.0, 1.6), (0.55, 1.6, 0.0)),
)
"""Free rectangles ``(origin, edge_u, edge_v)``: a sign hanging from the ceiling facing the camera
and a board leaning against the left wall."""

TEXEL_SIZE = 0.01
"""Texture resolution: metres per texel at mip level 0."""

WALK_PERIOD = 80
"""Frames per loop of the ``walk`` and ``pan`` paths."""

DEPTH_SCALE = 5000.0
"""TUM depth PNG convention: stored value = depth in metres * DEPTH_SCALE, 0 = invalid."""

_Z_NEAR = 0.05
_EDGE_TOL = 1e-6


@dataclass(frozen=True)
class Scene:
    """Textured planar rectangles ``origins[k] + a * edges_u[k] + b * edges_v[k]``, a, b in [0, 1].

    Texture coordinate ``a`` runs along the columns, ``b`` along the rows of rectangle ``k``'s
    texture.  All mip levels of all textures are stored flattened (row-major) in one atlas.

    Attributes:
        origins: ``(K, 3)`` float64 world corner of each rectangle.
        edges_u: ``(K, 3)`` float64 edge along the texture columns.
        edges_v: ``(K, 3)`` float64 edge along the texture rows (orthogonal to ``edges_u``).
        atlas: ``(T, 3)`` float32 RGB texels in [0, 255].
        mip_offset: ``(K, L)`` int64 atlas index of texel (0, 0) of level ``l`` of rectangle ``k``
            (levels past a texture's coarsest repeat the coarsest).
        mip_shape: ``(K, L, 2)`` int64 ``(rows, cols)`` of each level.
        texel_size: metres per texel at level 0.
    """

    origins: np.ndarray
    edges_u: np.ndarray
    edges_v: np.ndarray
    atlas: np.ndarray
    mip_offset: np.ndarray
    mip_shape: np.ndarray
    texel_size: float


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
    """

    images: np.ndarray
    depths: np.ndarray
    poses_c2w: np.ndarray
    timestamps: np.ndarray
    intrinsics: np.ndarray
    scene: Scene

    def c2w_matrices(self) -> np.ndarray:
        """Camera-to-world matrices ``(N, 4, 4)`` float64."""
        return pose_to_matrix(self.poses_c2w)


def pose_to_matrix(poses: np.ndarray) -> np.ndarray:
    """``[tx ty tz qx qy qz qw]`` poses ``(..., 7)`` -> matrices ``(..., 4, 4)`` float64."""
    poses = np.asarray(poses, dtype=np.float64)
    flat = poses.reshape(-1, 7)
    T = np.tile(np.eye(4), (len(flat), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(flat[:, 3:]).as_matrix()
    T[:, :3, 3] = flat[:, :3]
    return T.reshape(*poses.shape[:-1], 4, 4)


def matrix_to_pose(T: np.ndarray) -> np.ndarray:
    """Matrices ``(..., 4, 4)`` -> poses ``[tx ty tz qx qy qz qw]`` ``(..., 7)``, ``qw >= 0``."""
    T = np.asarray(T, dtype=np.float64)
    flat = T.reshape(-1, 4, 4)
    quats = Rotation.from_matrix(flat[:, :3, :3]).as_quat()
    quats[quats[:, 3] < 0] *= -1.0
    return np.concatenate([flat[:, :3, 3], quats], axis=1).reshape(*T.shape[:-2], 7)


def intrinsics_for(size: tuple[int, int], hfov_deg: float = 60.0) -> np.ndarray:
    """Square-pixel pinhole intrinsics ``(4,)`` ``[fx fy cx cy]`` for an ``(H, W)`` image.

    ``fx = fy`` gives a horizontal field of view of ``hfov_deg``; the principal point is the image
    centre ``((W - 1) / 2, (H - 1) / 2)`` (pixel centres at integer coordinates).
    """
    h, w = size
    f = 0.5 * w / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([f, f, (w - 1) / 2.0, (h - 1) / 2.0])


def _room_rects() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(origin, edge_u, edge_v)`` of every rectangle of the room, its boxes and panels."""
    (x0, x1), (z0, z1), height = ROOM_X, ROOM_Z, FLOOR_Y - CEILING_Y
    quads = [
        ((x0, FLOOR_Y, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, CEILING_Y, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, CEILING_Y, z0), (0, 0, z1 - z0), (0, height, 0)),
        ((x1, CEILING_Y, z0), (0, 0, z1 - z0), (0, height, 0)),
        ((x0, CEILING_Y, z1), (x1 - x0, 0, 0), (0, height, 0)),
        ((x0, CEILING_Y, z0), (x1 - x0, 0, 0), (0, height, 0)),
    ]
    for cx, cz, sx, sz, h in BOXES:
        bx0, bx1, bz0, bz1, top = cx - sx / 2, cx + sx / 2, cz - sz / 2, cz + sz / 2, FLOOR_Y - h
        quads += [
            ((bx0, top, bz0), (sx, 0, 0), (0, h, 0)),
            ((bx0, top, bz1), (sx, 0, 0), (0, h, 0)),
            ((bx0, top, bz0), (0, 0, sz), (0, h, 0)),
            ((bx1, top, bz0), (0, 0, sz), (0, h, 0)),
        ]
        if h < height:
            quads.append(((bx0, top, bz0), (sx, 0, 0), (0, 0, sz)))
    quads += list(PANELS)
    return [tuple(np.asarray(q, dtype=np.float64) for q in quad) for quad in quads]


def _fractal_noise(shape: tuple[int, int], channels: int, scales: tuple[int, ...],
                   rng: np.random.Generator) -> np.ndarray:
    """Sum of smooth Gaussian noise octaves, each of unit std: ``(h, w, channels)`` float32, std ~1.

    Octave ``s`` is white noise on a grid of spacing ``s`` texels, upsampled bicubically.
    """
    h, w = shape
    out = np.zeros((h, w, channels), np.float32)
    for s in scales:
        grid = rng.standard_normal((h // s + 4, w // s + 4, channels)).astype(np.float32)
        up = cv2.resize(grid, (grid.shape[1] * s, grid.shape[0] * s), interpolation=cv2.INTER_CUBIC)
        up = up.reshape(up.shape[0], up.shape[1], channels)[s:s + h, s:s + w]
        out += up / up.std()
    return out / math.sqrt(len(scales))


def _marks(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Random blobs, strokes and letters: colour offsets ``(h, w, 3)`` float32 in [-1, 1], 0: none.

    Counts scale with the area, so the density is the same on every surface.
    """
    h, w = shape
    canvas = np.full((h, w, 3), 128, np.uint8)
    area = h * w

    def colour() -> tuple[int, int, int]:
        return tuple(int(c) for c in rng.integers(0, 256, 3))

    def point() -> tuple[int, int]:
        return int(rng.integers(0, w)), int(rng.integers(0, h))

    for _ in range(area // 1200):
        axes = np.exp(rng.uniform(math.log(3), math.log(40), 2)).astype(int)
        cv2.ellipse(canvas, point(), (int(axes[0]), int(axes[1])), float(rng.uniform(0, 180)),
                    0, 360, colour(), -1, cv2.LINE_AA)
    for _ in range(area // 4000):
        steps = rng.normal(0, 25, (int(rng.integers(3, 9)), 2)).cumsum(0) + point()
        cv2.polylines(canvas, [steps.astype(np.int32)], False, colour(), int(rng.integers(1, 5)),
                      cv2.LINE_AA)
    letters = string.ascii_uppercase + string.digits
    for _ in range(area // 5000):
        text = "".join(rng.choice(list(letters), int(rng.integers(2, 7))))
        cv2.putText(canvas, text, point(), int(rng.integers(0, 8)), float(rng.uniform(0.4, 1.6)),
                    colour(), int(rng.integers(1, 4)), cv2.LINE_AA)
    return (canvas.astype(np.float32) - 128.0) / 127.0


def make_texture(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A procedural texture ``(h, w, 3)`` float32 RGB in [0, 255].

    Luminance noise at 2..128 texels, colour noise at 8..128 texels, plus blobs, strokes and
    letters; the noise shows through the marks, so no region is flat.
    """
    lum = _fractal_noise(shape, 1, (2, 4, 8, 16, 32, 64, 128), rng)
    chroma = _fractal_noise(shape, 3, (8, 32, 128), rng)
    tex = 128.0 + 40.0 * lum + 28.0 * chroma + 75.0 * _marks(shape, rng)
    return np.clip(tex, 0.0, 255.0)


def _mipmaps(texture: np.ndarray) -> list[np.ndarray]:
    """Gaussian pyramid of ``(h, w, 3)`` float32, halving until the short side is below 8 texels."""
    levels = [texture]
    while min(levels[-1].shape[:2]) >= 8:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def make_scene(seed: int = 0) -> Scene:
    """The textured room: fixed geometry (module constants), textures drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    rects = _room_rects()
    pyramids = []
    for _, edge_u, edge_v in rects:
        shape = (math.ceil(np.linalg.norm(edge_v) / TEXEL_SIZE),
                 math.ceil(np.linalg.norm(edge_u) / TEXEL_SIZE))
        pyramids.append(_mipmaps(make_texture(shape, rng)))
    shapes = [[tex.shape[:2] for tex in pyramid] for pyramid in pyramids]
    n_levels = max(len(levels) for levels in shapes)
    mip_shape = [levels + levels[-1:] * (n_levels - len(levels)) for levels in shapes]
    mip_offset, start = [], 0
    for levels in shapes:
        level_starts = [start + int(n) for n in np.cumsum([0] + [r * c for r, c in levels[:-1]])]
        mip_offset.append(level_starts + level_starts[-1:] * (n_levels - len(levels)))
        start += sum(r * c for r, c in levels)
    return Scene(
        origins=np.stack([r[0] for r in rects]),
        edges_u=np.stack([r[1] for r in rects]),
        edges_v=np.stack([r[2] for r in rects]),
        atlas=np.concatenate([t.reshape(-1, 3) for p in pyramids for t in p]).astype(np.float32),
        mip_offset=np.array(mip_offset, np.int64),
        mip_shape=np.array(mip_shape, np.int64),
        texel_size=TEXEL_SIZE,
    )


def camera_path(n_frames: int, kind: str = "walk", seed: int = 0) -> np.ndarray:
    """Smooth camera-to-world poses ``(N, 4, 4)`` float64 inside the room.

    Kinds (``theta = 2 pi i / WALK_PERIOD`` for frame ``i``):

    - ``walk``: the centre runs an ellipse ``x = 1.1 sin(theta)``, ``z = 1.3 (1 - cos(theta))``
      (forward and sideways, 8.6-10.2 cm a frame) with a 5 cm vertical bob; yaw 0.2 rad (turning
      with the sideways motion), pitch 0.06 rad (around 0.05 rad down) and roll 0.04 rad oscillate
      at 1, 2 and 3 cycles per loop.  Median image motion at 320 px wide, 60 deg: 2.6-11 px a frame.
    - ``pan``: a fixed centre at the origin, yaw 0.35 rad, pitch and roll as ``walk`` (pure
      rotation).
    - ``static``: frame 0 of ``walk`` repeated (a camera that never moves).

    ``seed`` sets the phases of the rotation oscillations.
    """
    if kind not in ("walk", "pan", "static"):
        raise ValueError(f"unknown camera path kind {kind!r}; use 'walk', 'pan' or 'static'")
    rng = np.random.default_rng(seed)
    phase = np.array([rng.uniform(-0.4, 0.4), *rng.uniform(0.0, 2.0 * math.pi, 2)])
    frames = np.zeros(n_frames) if kind == "static" else np.arange(n_frames)
    theta = 2.0 * math.pi * frames / WALK_PERIOD
    pitch = -0.05 + 0.06 * np.sin(2.0 * theta + phase[1])
    roll = 0.04 * np.sin(3.0 * theta + phase[2])
    if kind == "pan":
        centres = np.zeros((n_frames, 3))
        yaw = 0.35 * np.sin(theta + phase[0])
    else:
        centres = np.stack(
            [1.1 * np.sin(theta), 0.05 * np.sin(2.0 * theta), 1.3 * (1.0 - np.cos(theta))], 1)
        yaw = 0.2 * np.sin(theta + phase[0])
    T = np.tile(np.eye(4), (n_frames, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("YXZ", np.stack([yaw, pitch, roll], 1)).as_matrix()
    T[:, :3, 3] = centres
    return T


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


def render_sequence(n_frames: int = 60, size: tuple[int, int] = (240, 320), hfov_deg: float = 60.0,
                    path: str = "walk", seed: int = 0, fps: float = 30.0,
                    supersample: int = 2) -> SyntheticSequence:
    """Render ``n_frames`` of :func:`camera_path` ``path`` through :func:`make_scene` ``seed``.

    Intrinsics from :func:`intrinsics_for` ``(size, hfov_deg)``; timestamps ``i / fps``.
    """
    scene = make_scene(seed)
    c2w = camera_path(n_frames, path, seed)
    intrinsics = intrinsics_for(size, hfov_deg)
    frames = [render(scene, T, intrinsics, size, supersample) for T in c2w]
    return SyntheticSequence(
        images=np.stack([f[0] for f in frames]),
        depths=np.stack([f[1] for f in frames]),
        poses_c2w=matrix_to_pose(c2w),
        timestamps=np.arange(n_frames) / fps,
        intrinsics=intrinsics,
        scene=scene,
    )


def write_tum_folder(seq: SyntheticSequence, out_dir: Path, depth: bool = True) -> None:
    """Write ``seq`` as a TUM-style folder (the layout of the datasets the project reads).

    Files: ``rgb/NNNNNN.png``, ``rgb.txt`` (``timestamp rgb/NNNNNN.png``), ``calib.txt``
    (``fx fy cx cy``), ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world)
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
    (out_dir / "calib.txt").write_text(" ".join(f"{v:.6f}" for v in seq.intrinsics) + "\n")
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


def _rect_areas(scene: Scene) -> np.ndarray:
    """Area of each rectangle ``(K,)`` in square metres."""
    return np.linalg.norm(np.cross(scene.edges_u, scene.edges_v), axis=1)


def sample_surface(scene: Scene, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """``n_points`` world points ``(n, 3)`` uniform over the scene's surface area.

    Includes surfaces that no camera of :func:`camera_path` sees (the back wall, parts hidden
    behind boxes).
    """
    areas = _rect_areas(scene)
    k = rng.choice(len(areas), size=n_points, p=areas / areas.sum())
    ab = rng.random((n_points, 2))
    return scene.origins[k] + ab[:, :1] * scene.edges_u[k] + ab[:, 1:] * scene.edges_v[k]


def surface_distance(scene: Scene, points: np.ndarray) -> np.ndarray:
    """Euclidean distance ``(n,)`` of world points ``(n, 3)`` to the nearest scene rectangle."""
    points = np.asarray(points, np.float64)
    rel = points[:, None, :] - scene.origins[None]
    a = np.clip((rel * scene.edges_u).sum(-1) / (scene.edges_u ** 2).sum(-1), 0.0, 1.0)
    b = np.clip((rel * scene.edges_v).sum(-1) / (scene.edges_v ** 2).sum(-1), 0.0, 1.0)
    closest = scene.origins + a[..., None] * scene.edges_u + b[..., None] * scene.edges_v
    return np.linalg.norm(points[:, None, :] - closest, axis=-1).min(1)


def backproject(depth: np.ndarray, c2w: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """World points ``(H, W, 3)`` float64 of the pixel centres of a depth map ``(H, W)``."""
    fx, fy, cx, cy = intrinsics
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = depth.astype(np.float64)
    cam = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def project(points: np.ndarray, c2w: np.ndarray,
            intrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates ``(..., 2)`` and camera z ``(...)`` of world points ``(..., 3)``."""
    cam = (points - c2w[:3, 3]) @ c2w[:3, :3]
    z = cam[..., 2]
    uv = projective.pinhole(torch.from_numpy(cam), torch.from_numpy(z),
                            torch.as_tensor(intrinsics, dtype=torch.float64)).numpy()
    return uv, z


def ground_truth_flow(depth_i: np.ndarray, depth_j: np.ndarray, c2w_i: np.ndarray,
                      c2w_j: np.ndarray, intrinsics: np.ndarray,
                      rel_tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Optical flow from frame i to frame j given by depth and poses.

    Args:
        depth_i, depth_j: ``(H, W)`` depth maps (0 = invalid).
        c2w_i, c2w_j: ``(4, 4)`` camera-to-world poses.
        intrinsics: ``(4,)`` ``[fx fy cx cy]``.
        rel_tol: a pixel counts as visible in j when its projected z and ``depth_j`` (bilinear at
            the projection) differ by less than ``rel_tol * z``.

    Returns:
        ``flow (H, W, 2)`` float32 ``(du, dv)`` and ``valid (H, W)`` bool: the pixel has depth,
        lands inside frame j and is not occluded there (this also drops most pixels that land on
        a depth edge of frame j).
    """
    h, w = depth_i.shape
    uv, z = project(backproject(depth_i, c2w_i, intrinsics), c2w_j, intrinsics)
    v, u = np.mgrid[0:h, 0:w]
    flow = (uv - np.stack([u, v], -1)).astype(np.float32)
    inside = (depth_i > 0) & (z > 0) & (uv >= 0).all(-1) & (uv <= (w - 1, h - 1)).all(-1)
    map_uv = np.where(inside[..., None], uv, 0.0).astype(np.float32)
    z_j = cv2.remap(depth_j.astype(np.float32), map_uv[..., 0], map_uv[..., 1], cv2.INTER_LINEAR)
    valid = inside & (np.abs(z_j - z) < rel_tol * z)
    return flow, valid
