"""Every option of a run, as typed dataclasses: the defaults of :class:`Config`, documented key by
key in ``config.yaml`` (a test keeps the two equal), which :mod:`lgu_recon.config.load` merges
presets, user files and CLI flags into; and the settings the run derives from them or fixes in
code (:class:`BAOptions`, :class:`UpsampleOptions`), and ``lgu-recon batch``'s options.  The
modules that take these options import them from here.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .model import SEMANTICS

CorrImpl = Literal["volume", "on_the_fly", "auto"]
VolumeDtype = Literal["auto", "float32", "float16"]

DEPTH_SOURCES = ("auto", "estimate")
UPSAMPLERS = ("bilateral", "bilinear")
FILTER_NEIGHBOURS = ("symmetric", "droid")
"""Named neighbour sets of the depth filter (:data:`lgu_recon.ops.depth_filter.NEIGHBOURS`)."""
COLMAP_FORMATS = ("binary", "text")
COLMAP_IMAGES = ("all", "keyframes")
TSDF_FRAMES = ("auto", "keyframes", "all")
DEPTH_FORMATS = ("png", "npy")
INPUT_KINDS = ("auto", "video", "photos")

REMEASURE_AUTO = {"mono video": 2.0, "rgbd video": 1.0, "photos": 1.0}
"""``matcher.classical.remeasure: auto`` by the kind of input (grid px; :meth:`ClassicalOptions.for_input`).
Monocular video: a keyframe's pose moves in many small frontend steps, and re-measuring after
every grid pixel costs time for no accuracy.  Measured with 2 against 1 (``--no-maps``, ATE after
Sim(3), wall time, 2-core VM): KITTI 07's first 160 frames 0.258 / 0.255 m, 64.5 / 98.2 s; two
300-frame stretches of a rendered room walk 8.9 / 14.8 and 5.4 / 5.6 mm, 61 / 76 and 71 / 77 s;
three 30-frame rooms within 0.5 mm.  RGB-D video keeps 1: with 2 the metric ATE of the 30-frame
rooms grew 0.37 -> 0.46 mm (exact depth) and 0.86 -> 1.94 mm (Kinect-class noise), while a
300-frame RGB-D stretch of the walk gained little (2.5 -> 2.3 mm, 85 -> 74 s).  Photos keep 1: a
pose starts far from its optimum, and re-measuring more often pays (Strecha castle 0.087 / 0.073
m, fountain 5.4 / 4.5 mm).  Flow at half the working resolution (``scale: 0.5``, with 2) on those
320x240 walks and rooms: 0.85-2.6x the ATE of 1, 20x on the room at 90 degrees; KITTI 0.275 m in
29.4 s (:data:`SCALE_AUTO_MIN_PX`)."""


SCALE_AUTO_MIN_PX = 40_000
"""``matcher.classical.scale: auto``: video takes the flow at half the working resolution when
that still has this many pixels (about 230x170), else at the working resolution; photos always
at the working resolution (:meth:`ClassicalOptions.for_input`).  The flow's cost is per pixel,
and so is the information a pose gets from it; below about this many pixels the half-resolution
flow loses texture the poses need.  Measured (``--no-maps``, ATE, flow at 1 / 0.5):
KITTI 07's first 160 frames (800x240; 400x120 = 48000 px at half) 0.265 / 0.271 m in 34.8 / 17.4 s
(idle 2-core VM); rendered room walks at 512x384 (49152 px at half), 200-300 frames: RGB-D
2.26 / 1.29, 0.54 / 0.54 (90 deg) and 0.16 / 0.24 mm (a pan), monocular 5.0 / 6.4 and 7.1 / 5.5 mm
(90 deg), every frame placed in both; at 384x288 (27648 px at half) RGB-D 1.15 / 1.48 mm and
monocular 5.2 / 11.6 mm, and at 320x240 (19200 px) 0.85-2.6x the ATE of full resolution, 20x at
90 degrees (:data:`REMEASURE_AUTO`).  Photos keep full resolution: their flow spans wide
baselines, and Strecha castle's 30 photos at half went from 0.072 to 6.41 m with every photo
passing its checks."""


def auto_kind(kind: str, depth: bool) -> str:
    """The key of :data:`REMEASURE_AUTO` for input of ``kind`` (``video`` | ``photos``) with
    sensor ``depth`` or without."""
    return "photos" if kind == "photos" else ("rgbd video" if depth else "mono video")


# -- matchers -------------------------------------------------------------------------------

@dataclass(frozen=True)
class ClassicalOptions:
    """Settings of :class:`lgu_recon.matchers.classical.ClassicalMatcher` (``matcher.classical``)."""

    preset: str = "medium"  # DIS preset: ultrafast | fast | medium
    fb_sigma: float = 1.0  # forward-backward error (px) at which confidence falls to 1/e
    photo_sigma: float = 0.1  # intensity difference (fraction of 255) at which it falls to 1/e
    texture_sigma: float = 4.0  # gradient magnitude (grey levels/px) below which it fades
    damping: float = 1e-3  # depth damping (eta) passed to the BA
    follow_min: float = 0.5
    """The motion filter's flow must carry at least this share of the reference's texture onto
    matching intensities (within ``photo_sigma``); below it the frame has moved past what the
    flow follows (a cut to another scene, a seed gone astray) and is a keyframe candidate
    (0 turns the check off)."""
    remeasure: float | str = "auto"
    """Re-measure an edge once its reprojection moved this far (grid px); ``auto``: by the
    kind of input (:data:`REMEASURE_AUTO`, settled by :meth:`for_input`)."""
    scale: float | str = "auto"
    """Resolution of the flow relative to the working size: 1, 0.5 or 0.25; ``auto``: by the
    input's kind and working size (:data:`SCALE_AUTO_MIN_PX`, settled by :meth:`for_input`)."""

    def __post_init__(self):
        if isinstance(self.remeasure, str) and self.remeasure != "auto":
            raise ValueError(f"classical remeasure must be 'auto' or grid pixels; got {self.remeasure!r}")
        if not isinstance(self.remeasure, str) and not self.remeasure > 0:
            raise ValueError(f"classical remeasure must be positive grid pixels; got {self.remeasure}")
        if not 0.0 <= self.follow_min < 1.0:
            raise ValueError(f"classical follow_min must be a share in [0, 1); got {self.follow_min}")
        if self.scale != "auto" and self.scale not in (1.0, 0.5, 0.25):
            raise ValueError(f"classical scale must be 1, 0.5 or 0.25 (a whole number of flow pixels "
                             f"per grid cell); got {self.scale}")

    def for_input(self, kind: str, depth: bool, size: tuple[int, int]) -> ClassicalOptions:
        """These options with ``auto`` settled for input of ``kind`` (``video`` | ``photos``),
        with sensor ``depth`` or without, worked at ``size`` ``(H, W)``."""
        remeasure = REMEASURE_AUTO[auto_kind(kind, depth)] if self.remeasure == "auto" else self.remeasure
        scale = self.scale
        if scale == "auto":
            half = (size[0] // 2) * (size[1] // 2)
            scale = 0.5 if kind == "video" and half >= SCALE_AUTO_MIN_PX else 1.0
        return dataclasses.replace(self, remeasure=remeasure, scale=scale)

    @property
    def settled(self) -> bool:
        """Whether no setting is ``auto`` any more."""
        return self.remeasure != "auto" and self.scale != "auto"


@dataclass(frozen=True)
class NetworkMatcherOptions:
    """Settings of :class:`lgu_recon.matchers.network.NetworkMatcher` (``matcher.network``)."""

    corr_impl: CorrImpl = "auto"
    """``volume``: all-pairs pyramid per edge (DROID/LGU frontend; 47.8 MiB per edge at 384x512 in
    fp32).  ``on_the_fly``: feature pyramid, memory linear in pixels (their backend; LGU applies no
    Gaussian mask there, as upstream).  ``auto``: volumes while they fit ``volume_budget_mb``,
    then on the fly for further new edges."""
    volume_budget_mb: float = 2048.0
    damping_scale: float = 0.2
    """DROID's inference BA damps depth with ``0.2 * eta`` (the BA adds its own 1e-7)."""
    chunk: int = 8
    """New edges whose correlation is built in one batch (bounds the peak memory)."""
    update_chunk: int = 64
    """Edges per batch of the update operator's per-edge layers: its activations, ~25 MB per
    edge at 384x512 in fp32, stay bounded however many edges global BA has."""
    volume_dtype: VolumeDtype = "auto"
    """Storage of the correlation volumes: ``float16`` halves their memory (DROID keeps them in
    fp16); ``auto`` is float16 on CUDA and float32 on the CPU, where fp16 arithmetic is slow."""
    lgu_semantics: str = "auto"
    """The rules an LGU checkpoint runs under (one of :data:`lgu_recon.config.model.SEMANTICS`):
    ``auto`` reads them from ``NAME.json`` beside ``NAME.pth`` (``lgu-recon train`` writes it) and
    takes a file without one as LGU-SLAM's; ``upstream`` / ``lgu-recon`` override
    (:func:`lgu_recon.model.checkpoints.resolve_semantics`)."""
    keep_upsample_masks: bool = True
    """Keep each frame's latest convex-upsampling logits for :meth:`lgu_recon.matchers.network.NetworkMatcher.upsample_mask`
    (576 x h x w values per keyframe)."""

    def __post_init__(self):
        if self.corr_impl not in ("volume", "on_the_fly", "auto"):
            raise ValueError(f"unknown corr_impl {self.corr_impl!r}; use volume, on_the_fly or auto")
        if self.volume_dtype not in ("auto", "float32", "float16"):
            raise ValueError(f"unknown volume_dtype {self.volume_dtype!r}; use auto, float32 or float16")
        if self.lgu_semantics not in SEMANTICS:
            raise ValueError(f"unknown lgu_semantics {self.lgu_semantics!r}; use one of {', '.join(SEMANTICS)}")
        if self.chunk < 1 or self.update_chunk < 1:
            raise ValueError("chunk and update_chunk must be >= 1")


# -- maps -----------------------------------------------------------------------------------

@dataclass
class MapsOptions:
    """Settings of the maps stage (lengths in scene units; ``None``: derived from the scene).

    ``depth_source``: ``auto`` uses valid sensor depth for metric input, ``estimate`` never.
    ``upsample``: ``bilateral`` (edge-aware, image-guided) or ``bilinear``.
    ``edge_ratio``: estimated pixels next to a depth discontinuity (3x3 grid inverse depth spanning
    more than this ratio, :func:`lgu_recon.recon.depth.smooth_mask`) are dropped; None keeps them.
    ``filter_*``: :func:`lgu_recon.ops.depth_filter.depth_filter` relative threshold, minimum count of
    agreeing neighbours, the fraction of the mean inverse depth to keep, and the neighbour set
    (``symmetric``: -3..+3, ``droid``: -1, -2, -3, +3, +4, +5).
    ``points_voxel``: voxel of ``points.ply`` (default ``points_voxel_px`` pixel footprints at the
    median depth).  ``tsdf_*`` / ``mesh_*``: the TSDF fusion (:mod:`lgu_recon.recon.tsdf`);
    ``tsdf_frames``: ``keyframes`` (their filtered depth), ``all`` (the sensor depth of every placed
    frame, for RGB-D input) or ``auto`` (``all`` where there is sensor depth).
    ``colmap_format``: ``binary`` | ``text``; ``colmap_images``: ``all`` input frames or
    ``keyframes`` (the model itself: :class:`SparseOptions`).  ``save_depth``: None, ``png`` or ``npy``.  ``device``: torch
    device of the depth work and open3d device of the TSDF (``cpu``, ``cuda``, ``cuda:1``).
    """

    enabled: bool = True
    depth_source: str = "auto"
    upsample: str = "bilateral"
    edge_ratio: float | None = 1.3
    filter_thresh: float = 0.02
    filter_count: int = 2
    filter_frac: float = 0.5
    filter_neighbours: str = "symmetric"
    points: bool = True
    points_voxel: float | None = None
    points_voxel_px: float = 1.5
    mesh: bool = True
    tsdf_voxel: float | None = None
    tsdf_voxel_metric: float = 0.01
    tsdf_voxel_px: float = 3.0
    tsdf_trunc_voxels: float = 4.0
    tsdf_depth_max: float | None = None
    tsdf_frames: str = "auto"
    tsdf_fuse_quantile: float = 0.8
    tsdf_noise_sigmas: float = 1.5
    tsdf_min_weight: float = 2.0
    tsdf_max_memory_mb: float = 4096.0
    mesh_min_component_frac: float = 0.002
    colmap: bool = True
    colmap_format: str = "binary"
    colmap_images: str = "all"
    save_depth: str | None = None
    device: str = "cpu"

    def check(self) -> None:
        """ValueError naming the first invalid setting."""
        choices = {"depth_source": DEPTH_SOURCES, "upsample": UPSAMPLERS,
                   "filter_neighbours": FILTER_NEIGHBOURS, "colmap_format": COLMAP_FORMATS,
                   "colmap_images": COLMAP_IMAGES, "tsdf_frames": TSDF_FRAMES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"maps.{name} = {getattr(self, name)!r}; use one of "
                                 f"{', '.join(allowed)}")
        if self.save_depth is not None and self.save_depth not in DEPTH_FORMATS:
            raise ValueError(f"maps.save_depth = {self.save_depth!r}; use png or npy")
        if self.filter_count < 0 or self.filter_thresh <= 0:
            raise ValueError("maps.filter_count >= 0 and maps.filter_thresh > 0 are required")
        if not 0 < self.tsdf_fuse_quantile <= 1 or not self.tsdf_noise_sigmas > 0:
            raise ValueError("maps.tsdf_fuse_quantile in (0, 1] and maps.tsdf_noise_sigmas > 0 "
                             "are required")


@dataclass
class TrackOptions:
    """Feature tracks measured in the images (:mod:`lgu_recon.recon.tracks`).

    ``max_features``: keypoints kept alive per frame; ``spacing``: least distance between
    keypoints and ``gate``: distance allowed between a measurement and its prediction by the SLAM,
    both as fractions of the image's long side; ``quality``: Shi-Tomasi's, relative to the frame's
    strongest corner; ``window`` / ``levels``: Lucas-Kanade's window side (px) and pyramid levels;
    ``fb_thresh``: forward-backward disagreement allowed (px); ``back``: frames before its
    first a new track is searched in; ``min_length``: frames a track must be seen in (3: two-view
    tracks are dropped, as COLMAP's triangulator does by default); ``workers``: threads measuring
    at once (0: torch's intra-op thread count, which follows ``OMP_NUM_THREADS``); the tracks do
    not depend on it.
    """

    max_features: int = 2000
    spacing: float = 0.01
    gate: float = 0.03
    quality: float = 0.005
    window: int = 21
    levels: int = 2
    fb_thresh: float = 0.5
    back: int = 20
    min_length: int = 3
    workers: int = 0

    def __post_init__(self):
        if self.workers < 0:
            raise ValueError(f"workers must be 0 (as many as torch's threads) or more, not {self.workers}")


INTRINSICS_MODES = ("auto", "fixed", "refine")
"""``calibration.intrinsics`` (``--intrinsics``)."""

FOCAL_FREE = ("focal", "fxfy")
"""``calibration.free``: one focal (square pixels) or fx and fy."""

LENSES = ("none", "k1", "k1k2")
"""Radial distortion the sparse model may estimate: none, k1 (COLMAP's SIMPLE_RADIAL), k1 and k2
(RADIAL)."""


@dataclass
class CalibrationConfig:
    """The focal length as an unknown (:mod:`lgu_recon.slam.calibration`).

    ``intrinsics``: ``fixed`` keeps the calibration as given; ``refine`` estimates the focal: the
    warm-up is tried with the given focal and with focal lengths ``focal_step`` apart whose fields
    of view across the long side span ``fov_range`` (degrees), each with ``search_iters`` updates
    per phase; the warm-up then runs in full with the one whose BA explains the flow best, the
    focal is free in the frontend's BA for ``frontend_keyframes`` keyframes after it and in global
    BA, and the sparse adjustment refines it at the export resolution; ``auto``: ``refine`` where
    the focal was guessed or read from EXIF, ``fixed`` where a calibration was given.  ``free``:
    a key of :data:`FOCAL_FREE`.  ``max_log_std``: an estimate whose marginal deviation (of
    log f) in the last global BA step exceeds this is reported as not converged.
    ``distortion`` (one of :data:`LENSES`): the radial distortion that the sparse model's
    adjustment estimates beside the focal, where tracking estimated the focal and the calibration
    gave no distortion; the working images and the keyframes' depth are re-undistorted with it
    before the maps (tracking itself assumes a pinhole).  Where that distortion moves a working
    image's points by more than ``retrack_fraction`` of its half-diagonal somewhere, tracking's
    pinhole was that wrong: the images are undistorted with the model's camera and tracked (and
    modelled) again.
    """

    intrinsics: str = "auto"
    free: str = "focal"
    fov_range: list[float] = field(default_factory=lambda: [30.0, 120.0])
    focal_step: float = 0.1
    search_iters: int = 4
    frontend_keyframes: int = 30
    max_log_std: float = 0.02
    distortion: str = "k1"
    retrack_fraction: float = 0.01

    def check(self) -> None:
        """ValueError naming the setting that has an unknown value."""
        if self.intrinsics not in INTRINSICS_MODES:
            raise ValueError(f"calibration.intrinsics = {self.intrinsics!r}; use one of "
                             f"{', '.join(INTRINSICS_MODES)}")
        if self.distortion not in LENSES:
            raise ValueError(f"calibration.distortion = {self.distortion!r}; use one of "
                             f"{', '.join(LENSES)}")
        if self.free not in FOCAL_FREE:
            raise ValueError(f"calibration.free = {self.free!r}; use one of {', '.join(FOCAL_FREE)}")
        lo_hi = self.fov_range
        if len(lo_hi) != 2 or not 5.0 <= lo_hi[0] <= lo_hi[1] <= 170.0:
            raise ValueError(f"calibration.fov_range = {lo_hi}: two fields of view in degrees, "
                             "the smaller first, between 5 and 170")
        if not 0.01 <= self.focal_step <= 1.0:
            raise ValueError(f"calibration.focal_step = {self.focal_step}: a fraction between "
                             "0.01 and 1")


@dataclass
class SparseOptions:
    """The sparse model (:mod:`lgu_recon.recon.sparse_model`): triangulation and bundle adjustment of
    the measured tracks with pycolmap, in pixels of the export images.

    ``refine``: bundle-adjust the poses too (else only the points, poses kept as tracked);
    ``max_error``: reprojection error above which an observation is an outlier (RANSAC and the
    filter after each adjustment); ``min_angle``: degrees of triangulation angle a point needs;
    ``loss_scale``: of the Cauchy loss, px; ``max_iterations`` / ``function_tolerance``: Ceres's, per adjustment (it stops when an
    iteration lowers the cost by less than that fraction; 1e-4 against 1e-6 halved the iterations,
    21 + 9 to 9 + 4 on KITTI 07's first 160 frames, and moved no ATE by more than 0.1 %: KITTI
    257.1 / 257.4 mm, Strecha fountain 2.507 / 2.507 mm, castle 29.81 / 29.83 mm, the rendered room
    RGB-D 0.741 / 0.742 mm and mono 1.693 / 1.695 mm, the mean reprojection errors within 0.001 px);
    ``intrinsics_tolerance``: Ceres's function tolerance instead where the adjustment refines the
    focal (and radial distortion): the cost is shallow along them and a loose stop leaves them
    short (``examples/room``'s first 12 frames, ``--intrinsics refine`` from a focal 3 % too long:
    refined focal +1.146 % off at 1e-4, 10 + 3 iterations, +0.747 % at 1e-6, 17 + 7);
    ``prior_steps``: standard deviation of the SLAM's camera centres as priors, in median
    distances between consecutive frames; ``prior_steps_depth``: the same where the tracking had
    sensor depth and a focal length that is not refined (metric centres placed by the depth too: on the synthetic rooms 0.1 moved them
    from 0.5 to 1.7 mm metric ATE with true depth and from 1.4 to 1.6 mm with Kinect-class noise,
    0.01 gave 0.4 and 0.9 mm at the same reprojection error, 0.13 px); ``export_size``: ``full`` (the input's), ``working``
    or a long side in pixels (:mod:`lgu_recon.io.export`); ``tracks``: :class:`TrackOptions`.
    Whether the adjustment refines the focal is the run's calibration mode
    (:class:`CalibrationConfig`), passed to :func:`~lgu_recon.recon.sparse_model.build_sparse`.
    """

    refine: bool = True
    prior_steps: float = 0.1
    prior_steps_depth: float = 0.01
    export_size: str = "full"
    max_error: float = 2.0
    min_angle: float = 1.5
    loss_scale: float = 1.0
    max_iterations: int = 50
    function_tolerance: float = 1e-4
    intrinsics_tolerance: float = 1e-6
    seed: int = 0
    tracks: TrackOptions = field(default_factory=TrackOptions)


# -- the depth sensor -------------------------------------------------------------------------

@dataclass(frozen=True)
class SensorOptions:
    """A depth camera's errors and what is done about them (``sensor``).

    ``sigma0`` + ``sigma2`` z^2: the random error (metres) of a depth ``z`` (metres); the defaults
    are a Kinect-class structured-light sensor's (Khoshelham and Elberink, Sensors 2012: about
    4 cm at 5 m).  ``range_max``: depth beyond it is dropped (None: keep all).  Flying pixels: a
    pixel whose 3x3 neighbourhood spans more than ``max(edge_ratio * z, edge_sigmas *
    sigma(z))`` of its nearest depth ``z`` straddles a depth edge and is dropped (None: keep).
    """

    sigma0: float = 0.001
    sigma2: float = 0.0016
    range_max: float | None = None
    edge_ratio: float | None = 0.05
    edge_sigmas: float = 6.0

    def sigma(self, depth):
        """Deviation (metres, same shape) of the depth (metres): numpy array or float."""
        return self.sigma0 + self.sigma2 * depth * depth

    def depth_at_sigma(self, sigma: float) -> float:
        """The depth whose deviation is ``sigma`` (0 when even the floor ``sigma0`` exceeds it)."""
        return math.sqrt(max(sigma - self.sigma0, 0.0) / self.sigma2) if self.sigma2 > 0 else math.inf

    def __post_init__(self):
        if self.sigma0 < 0 or self.sigma2 < 0 or self.sigma0 + self.sigma2 <= 0:
            raise ValueError("sensor.sigma0 and sensor.sigma2 must be >= 0, not both 0")
        if self.range_max is not None and not self.range_max > 0:
            raise ValueError(f"sensor.range_max = {self.range_max}; give metres > 0 or null")
        if self.edge_ratio is not None and not self.edge_ratio > 0:
            raise ValueError(f"sensor.edge_ratio = {self.edge_ratio}; give a ratio > 0 or null")


# -- the run --------------------------------------------------------------------------------

@dataclass
class InputConfig:
    stride: int = 1
    start: int = 0
    end: int | None = None
    image_size: list[int] | None = None
    target_area: int = 384 * 512
    depth_scale: float = 5000.0
    mono: bool = False
    kind: str = "auto"
    """``video``, ``photos`` (every image a keyframe candidate) or ``auto``: photos when the
    frames are 0.5 s or more apart or have no capture times (:attr:`lgu_recon.io.frames.Sequence.kind`)."""

    def __post_init__(self):
        if self.kind not in INPUT_KINDS:
            raise ValueError(f"unknown input kind {self.kind!r}; use one of {', '.join(INPUT_KINDS)}")

    def kind_of(self, found: str) -> str:
        """The kind a run takes its input for: ``kind``, or with ``auto`` the kind ``found`` in
        the input (:attr:`lgu_recon.io.frames.Sequence.kind`)."""
        return found if self.kind == "auto" else self.kind


@dataclass
class MatcherConfig:
    name: str = "classical"
    weights: str | None = None
    classical: ClassicalOptions = field(default_factory=ClassicalOptions)
    network: NetworkMatcherOptions = field(default_factory=NetworkMatcherOptions)


@dataclass
class TrackingConfig:
    warmup: int = 8
    filter_thresh: float = 2.4
    keyframe_thresh: float = 4.0
    frontend_thresh: float = 16.0
    frontend_window: int = 25
    frontend_radius: int = 2
    frontend_nms: int = 1
    max_age: int = 25
    max_factors: int = 48
    beta: float = 0.3
    init_iters: int = 8
    iters1: int = 4
    iters2: int = 2
    motion_model: str = "constant_velocity"
    huber: float | None = 1.0
    depth_weight: float = 3.0
    """RGB-D: weight of the point-to-plane residuals between the sensor depth maps
    (:mod:`lgu_recon.ops.point_to_plane`) in every BA, relative to the flow's; 0: off.
    Measured (metric ATE, trajectory only, synthetic rooms): 0 / 1 / 3 / 10 gave 4.75 / 1.95 /
    1.36 / 1.62 mm with Kinect-class noise, 1.81 / 0.64 / 0.47 / 0.56 mm with true depth, and
    5.48 / 2.95 / 2.33 / 1.80 mm on a 250-frame walk."""
    depth_gate: float = 0.05
    """RGB-D: depth pairs further apart along the normal than this fraction of the depth are not
    one surface."""
    init_radius: int = 3
    """Warm-up: every pair of keyframes at most this far apart is an edge."""
    init_proximity_radius: int = 2
    """Warm-up proximity edges: temporal neighbours always connected, and the NMS radius."""
    init_proximity_nms: int = 2
    init_keep: int = 4
    """After the warm-up, edges from all but the newest this many keyframes become inactive."""
    depth_init_window: int = 4
    """A new keyframe's inverse depth starts as the mean over this many previous keyframes."""
    frontend_sources: int = 5
    """New proximity edges start at the newest this many keyframes."""
    proximity_max_flow: float = 100.0
    """Pairs whose induced flow (grid px) exceeds this are never proximity edges."""
    inactive_margin: int = 3
    """Inactive edges join the BA when both ends lie at most this many keyframes before the window."""
    sparse_fallback: bool = True
    """Place a frame by SIFT matches (:mod:`lgu_recon.slam.registration`) where dense tracking
    fails on it; without, such a frame is marked lost at once."""
    min_confidence: float = 0.5
    """A new keyframe or filled frame whose edges' mean confidence is under this share of the
    accepted keyframes' median is placed again by features, and marked lost if still under."""
    min_agreement: float = 0.8
    relocalise_keyframes: int = 30
    """A keyframe the last three keyframes cannot place by features is tried against this many
    before them (newest first) before it is lost."""
    cut_after: int = 3
    """This many keyframe candidates in a row that cannot be placed end the segment: a new one,
    with a fresh map, starts at the first of them."""
    """The share of its verified SIFT matches a pose must explain: a warm-up pair of keyframes
    under it restarts the warm-up from features, and a frame placed by features and tracked again
    under it is lost."""


@dataclass
class BackendConfig:
    enabled: bool = True
    thresh: float = 22.0
    radius: int = 2
    nms: int = 3
    steps: int = 12
    factors_per_frame: int = 16
    lm: float = 1e-5
    """Relative (Levenberg-Marquardt) damping of the pose system in global BA."""
    ep: float = 0.01
    """Absolute damping of the pose system in global BA."""


@dataclass
class FillerConfig:
    """The trajectory filler (:mod:`lgu_recon.slam.filler`): at most ``iters`` motion-only
    updates of each chunk of frames, fewer once an update moves no edge's reprojection by
    ``tolerance`` grid px (mean over its cells)."""

    iters: int = 6
    tolerance: float = 1e-3
    flow_scale: float = 1.0
    """The classical matcher's flow for a video's filled frames, relative to tracking's: 1 or
    0.5.  Half is faster and costs some accuracy, measured on 3cbe2ee (whose motion filter
    seeded its flow, as now): the room's 400-frame walk (RGB-D, 240x320, 340 filled
    frames, six updates each, one run after the other) 21 against 53 ms a frame, ATE 3.81
    against 3.70 mm; examples/room's ATE over its path (refined) 0.025 % against 0.016 %;
    KITTI 07's first 160 trajectory-only 0.2764 against 0.2752 m."""

    def __post_init__(self):
        if self.flow_scale not in (1.0, 0.5):
            raise ValueError(f"filler.flow_scale must be 1 or 0.5; got {self.flow_scale}")


@dataclass
class OutputConfig:
    plots: bool = True


@dataclass
class Config:
    input: InputConfig = field(default_factory=InputConfig)
    matcher: MatcherConfig = field(default_factory=MatcherConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    filler: FillerConfig = field(default_factory=FillerConfig)
    maps: MapsOptions = field(default_factory=MapsOptions)
    sensor: SensorOptions = field(default_factory=SensorOptions)
    sparse: SparseOptions = field(default_factory=SparseOptions)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    device: str = "cpu"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# -- lgu-recon batch ------------------------------------------------------------------------

@dataclass(frozen=True)
class BatchOptions:
    """What ``lgu-recon batch`` was asked to do (the command's options)."""

    manifest: Path
    out: Path
    workers: int | None = None
    gpus: str | None = None
    threads: int | None = None
    timeout: float | None = None
    force: bool = False
    quiet: bool = False
    pipeline: str | None = None
    config: Path | None = None
    flags: tuple[str, ...] = ()
    ray_address: str | None = None
    task_cpus: float | None = None
    task_gpus: float | None = None
    task_memory_mb: float | None = None


@dataclass(frozen=True)
class BAOptions:
    """Solver settings of one :func:`dense_ba` call."""

    iters: int = 2
    lm: float = 1e-4  # relative (Levenberg-Marquardt) damping of the pose system diagonal
    ep: float = 0.1  # absolute damping of the pose system diagonal
    huber: float | None = None  # Huber threshold on the residual norm in grid pixels (None: off)
    sensor_weight: float = 0.05  # weight of the inverse-depth prior where disps_sens > 0
    motion_only: bool = False  # optimise poses only, depths fixed
    chunk: int = 1 << 24  # max elements of the E blocks in one batched Schur product
    # the point-to-plane term between sensor depth maps (ops.point_to_plane): weight of a
    # residual of one sensor deviation relative to a flow residual of one grid pixel at full
    # confidence (0: off), the association gate as a fraction of depth, the noise model
    depth_weight: float = 0.0
    depth_gate: float = 0.05
    sensor: SensorOptions = field(default_factory=SensorOptions)


@dataclass(frozen=True)
class UpsampleOptions:
    """Joint bilateral (local-linear) upsampling of grid inverse depth, guided by the image.

    The spatial weight is the bilinear tent ``(1 - |dx|)(1 - |dy|)`` over the 4 block centres
    around each pixel, so uniform colour weights give exactly bilinear upsampling.
    ``sigma_color``: range Gaussian on RGB in [0, 1] between the working pixel and each tap's
    8x8 block mean colour; ``ridge``: slope regularisation relative to the weight sum;
    ``chunk``: keyframes processed at once (memory ~ ``60 chunk H W`` floats).
    """

    sigma_color: float = 0.15
    ridge: float = 1e-3
    chunk: int = 4
