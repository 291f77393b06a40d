# lgu-recon defaults. Every setting, its default and what it does.
# Precedence (lowest first): these defaults < --pipeline NAME (lgu_recon/presets/NAME.yaml) < --config FILE < CLI flags.
# A user file may set any subset of these keys; unknown keys are an error.

input:
  stride: 1               # use every N-th frame (--stride)
  start: 0                # first frame index (--start)
  end: null               # stop before this frame index; null = to the end (--end)
  image_size: null        # working [height, width], multiples of 8; null = keep the aspect ratio at ~target_area (--image-size WxH)
  target_area: 196608     # working pixels when image_size is null (384*512, DROID-SLAM's demo); never upscales
  depth_scale: 5000.0     # depth PNG units per metre (TUM convention) (--depth-scale)
  mono: false             # ignore sensor depth even if present (--mono)
  kind: auto              # video | photos (every image a keyframe candidate) | auto: photos when frames are >= 0.5 s apart or have no capture times

matcher:
  name: classical         # correspondence model: classical (OpenCV DIS flow, no weights needed) (--matcher)
  weights: null           # network checkpoint for learned matchers
  classical:
    preset: medium        # DIS preset: ultrafast | fast | medium
    fb_sigma: 1.0         # forward-backward flow error (px) at which confidence falls to 1/e
    photo_sigma: 0.1      # intensity difference (fraction of 255) at which confidence falls to 1/e
    texture_sigma: 4.0    # image gradient (grey levels / px) below which confidence fades (sky, blank walls)
    damping: 0.001        # depth damping (DROID's eta) in the bundle adjustment
    follow_min: 0.5       # motion filter: a frame whose flow from the last keyframe carries under this share of its texture onto matching intensities has moved past what the flow follows: a keyframe candidate (0: off)
    remeasure: auto       # re-measure an edge once the estimate moved its reprojection this far (grid px); auto: 2 for monocular video, 1 for RGB-D video and photos (config/options.py REMEASURE_AUTO says why)
    scale: auto           # flow resolution relative to the working size: 1 | 0.5 | 0.25 (faster, coarser) | auto: 0.5 for video whose half-resolution flow keeps 40000 px, else 1 (config/options.py SCALE_AUTO_MIN_PX says why)
  network:                # the droid / lgu matchers
    corr_impl: auto       # volume (all-pairs pyramid per edge) | on_the_fly (memory linear in pixels) | auto (volumes within volume_budget_mb)
    volume_budget_mb: 2048.0   # memory for correlation volumes before new edges go on the fly
    damping_scale: 0.2    # depth damping = this * the network's eta (DROID's inference factor)
    chunk: 8              # new edges whose correlation is built in one batch
    update_chunk: 64      # edges per batch of the update operator (bounds its activations in global BA)
    volume_dtype: auto    # float16 | float32 | auto (float16 on CUDA, float32 on the CPU)
    lgu_semantics: auto   # rules an LGU checkpoint runs under: auto (NAME.json beside NAME.pth, else LGU-SLAM's) | upstream | lgu-recon (--lgu-semantics)
    keep_upsample_masks: true  # keep each keyframe's convex-upsampling mask for the depth maps

tracking:                 # motion filter and frontend (local BA over a sliding window), DROID-SLAM's policy
  warmup: 8               # keyframes collected before initialisation
  filter_thresh: 2.4      # mean motion (1/8-grid px) that makes a frame a keyframe
  keyframe_thresh: 4.0    # a keyframe closer than this (mean induced flow, grid px) to its neighbour is removed
  frontend_thresh: 16.0   # max induced flow (grid px) of a proximity edge in the window
  frontend_window: 25     # keyframes in the local BA window
  frontend_radius: 2      # temporal neighbours always connected
  frontend_nms: 1         # non-maximum suppression radius for proximity edges
  max_age: 25             # updates after which an edge becomes an inactive (fixed) measurement
  max_factors: 48         # max active edges in the frontend
  beta: 0.3               # weight of rotation in the induced-flow distance (the rest is translation only)
  init_iters: 8           # updates in each of the two warm-up phases
  iters1: 4               # updates after adding a keyframe
  iters2: 2               # further updates when the keyframe is kept
  motion_model: constant_velocity   # initial pose of a new keyframe: constant_velocity | static
  huber: 1.0              # Huber threshold on BA residuals (grid px); null = plain least squares
  depth_weight: 3.0       # RGB-D: weight of point-to-plane residuals between sensor depth maps, relative to the flow's (a residual of one sensor deviation vs one grid pixel at full confidence); 0 = off
  depth_gate: 0.05        # RGB-D: depth pairs further apart along the normal than this fraction of the depth are not one surface
  init_radius: 3          # warm-up: every pair of keyframes at most this far apart is an edge
  init_proximity_radius: 2   # warm-up proximity edges: temporal neighbours always connected
  init_proximity_nms: 2   # warm-up proximity edges: non-maximum suppression radius
  init_keep: 4            # after the warm-up, edges from all but the newest N keyframes become inactive
  depth_init_window: 4    # a new keyframe's inverse depth starts as the mean over this many previous keyframes
  frontend_sources: 5     # new proximity edges start at the newest N keyframes
  proximity_max_flow: 100.0   # pairs with a larger induced flow (grid px) are never proximity edges
  inactive_margin: 3      # inactive edges join the BA when both ends lie at most N keyframes before the window
  sparse_fallback: true   # place a frame by SIFT matches where dense tracking fails on it (false: mark it lost)
  min_confidence: 0.5     # keyframe / filled frame under this share of the keyframes' median edge confidence: re-place by features, else lost
  min_agreement: 0.8      # a pose must explain this share of its verified SIFT matches: else the warm-up is re-placed by features, a feature-placed frame lost
  relocalise_keyframes: 30 # a keyframe the last 3 cannot place by features is tried against this many before them
  cut_after: 3            # this many keyframe candidates in a row that cannot be placed start a new segment (a cut)

backend:                  # global BA over all keyframes at the end
  enabled: true
  thresh: 22.0            # max induced flow (grid px) of a proximity (loop) edge
  radius: 2               # temporal neighbours always connected
  nms: 3                  # non-maximum suppression radius
  steps: 12               # update steps (each: fresh correspondences, 2 Gauss-Newton iterations)
  factors_per_frame: 16   # edge budget = factors_per_frame * keyframes
  lm: 1.0e-05             # relative (Levenberg-Marquardt) damping of the pose system
  ep: 0.01                # absolute damping of the pose system

filler:                   # non-keyframes against their two keyframes
  iters: 6                # motion-only BA updates for each non-keyframe, at most
  tolerance: 0.001        # fewer once an update moves no edge's reprojection by this much (grid px, mean over its cells)
  flow_scale: 1.0         # a video's filled frames: the classical flow at this times tracking's resolution (1 | 0.5: half the filling time, some accuracy)

maps:                     # dense depth, multi-view filter, point cloud, TSDF mesh, COLMAP model (lgu_recon/recon/maps.py)
  enabled: true           # false (--no-maps): trajectory only
  depth_source: auto      # auto: valid sensor depth replaces the estimate for RGB-D; estimate: never
  upsample: bilateral     # 1/8-grid depth to working resolution: bilateral (edge-aware, image-guided) | bilinear
  edge_ratio: 1.3         # drop estimated pixels next to depth jumps (3x3 grid inverse depth spanning more than this ratio); null keeps them
  filter_thresh: 0.02     # multi-view filter: a neighbour agrees when its depth is within this relative difference
  filter_count: 2         # keep pixels with at least this many agreeing neighbour keyframes
  filter_frac: 0.5        # and inverse depth above this fraction of the keyframe's mean
  filter_neighbours: symmetric   # symmetric: keyframes -3..+3; droid: -1,-2,-3,+3,+4,+5 (DROID-SLAM's quirk)
  points: true            # write points.ply (xyz, rgb, normals)
  points_voxel: null      # voxel size of points.ply in scene units; null: points_voxel_px pixel footprints at the median depth
  points_voxel_px: 1.5
  mesh: true              # write mesh.ply (TSDF fusion in open3d's VoxelBlockGrid) (--no-mesh to skip)
  tsdf_voxel: null        # TSDF voxel in scene units; null: from the sensor noise for RGB-D (at least tsdf_voxel_metric), tsdf_voxel_px pixel footprints for mono
  tsdf_voxel_metric: 0.01 # metres: the smallest voxel of an RGB-D run
  tsdf_voxel_px: 3.0
  tsdf_trunc_voxels: 4.0  # truncation distance in voxels
  tsdf_depth_max: null    # ignore depth beyond this (scene units); null: RGB-D, where the sensor noise exceeds the truncation / tsdf_noise_sigmas; mono, the largest depth
  tsdf_frames: auto       # keyframes (their filtered depth) | all (the sensor depth of every placed frame) | auto: all for RGB-D
  tsdf_fuse_quantile: 0.8 # RGB-D: the truncation holds tsdf_noise_sigmas deviations of the sensor noise at this quantile of the depth
  tsdf_noise_sigmas: 1.5
  tsdf_min_weight: 2.0    # voxels observed fewer times are not meshed
  tsdf_max_memory_mb: 4096.0   # cap on the voxel-block hash map
  mesh_min_component_frac: 0.002   # remove connected components with fewer triangles than this fraction
  colmap: true            # write the COLMAP model OUT/sparse/0 and its undistorted images OUT/images (see sparse:)
  colmap_format: binary   # binary | text (--colmap-format)
  colmap_images: all      # all input frames | keyframes (--colmap-images)
  save_depth: null        # also write keyframe depth maps: png (16-bit, scale in the report) | npy (--save-depth)
  device: cpu             # torch device of the depth work and open3d device of the TSDF

sparse:                   # the COLMAP model OUT/sparse/N: tracks measured in the images, refined with pycolmap
  refine: true            # bundle-adjust poses and points (else points only); the refined poses replace the SLAM's everywhere
  prior_steps: 0.1        # the SLAM's camera centres as priors of the adjustment, std in median frame-to-frame distances
  prior_steps_depth: 0.01 # the same for a run tracked with sensor depth (metric centres the depth placed too)
  export_size: full       # full (the input's resolution) | working | a long side in pixels (--export-size)
  max_error: 2.0          # px: observations beyond are outliers (RANSAC triangulation, filter after each adjustment)
  min_angle: 1.5          # degrees of triangulation angle a point needs
  loss_scale: 1.0         # px, of the Cauchy loss
  max_iterations: 50      # Ceres iterations per adjustment (two adjustments)
  function_tolerance: 1.0e-4   # Ceres stops when an iteration lowers the cost by less than this fraction
  intrinsics_tolerance: 1.0e-6 # the same where the focal (and lens) are refined: the cost is shallow along them
  seed: 0                 # RANSAC's
  tracks:
    max_features: 2000    # keypoints kept alive per frame
    spacing: 0.01         # least distance between keypoints, fraction of the long side
    gate: 0.03            # largest distance of a measurement from its prediction by the SLAM, fraction of the long side
    quality: 0.005        # Shi-Tomasi quality, relative to the strongest corner
    window: 21            # Lucas-Kanade window, px
    levels: 2             # Lucas-Kanade pyramid levels
    fb_thresh: 0.5        # px of forward-backward disagreement allowed (in the anchor's pixels)
    back: 20              # frames before its first that a new track is searched in
    min_length: 3         # frames a track must be seen in (two-view tracks dropped, as COLMAP's triangulator does)
    workers: 0            # threads measuring tracks at once (0: as many as torch's, OMP_NUM_THREADS); same tracks for any

sensor:                   # the depth camera of RGB-D input (lgu_recon/io/sensor_depth.py)
  sigma0: 0.001           # random error sigma0 + sigma2 z^2 (metres) of a depth z (metres); Kinect-class defaults (4 cm at 5 m)
  sigma2: 0.0016
  range_max: null         # metres: depth beyond is dropped (and counted in the report); null keeps all
  edge_ratio: 0.05        # flying pixels: a pixel whose 3x3 neighbourhood spans more than max(edge_ratio z, edge_sigmas sigma(z)) is dropped; null keeps them
  edge_sigmas: 6.0

output:
  plots: true             # write trajectory.png

device: cpu               # torch device (cpu, cuda, cuda:1, ...)

calibration:              # the focal length as an unknown (lgu_recon/slam/calibration.py)
  intrinsics: auto        # auto: refine when the focal was guessed (no calibration) or read from EXIF, else fixed | fixed: as given | refine (--intrinsics)
  free: focal             # focal: one focal length (square pixels) | fxfy: fx and fy
  fov_range: [30.0, 120.0]  # fields of view (degrees across the long side) the focal hypotheses span
  focal_step: 0.1         # hypotheses this fraction apart (the warm-up finds its map from about -6 % to +18 % of the true focal on KITTI)
  search_iters: 4         # updates per warm-up phase when a hypothesis is tried (video: the flow residual decides; photos: SIFT matches an essential matrix explains)
  frontend_keyframes: 30  # after the warm-up the focal is free in the frontend's BA for this many keyframes, then fixed until global BA frees it again
  max_log_std: 0.02       # an estimate whose marginal deviation of log f (last global BA step) exceeds this did not converge: warning, naming --calib
  distortion: k1          # radial distortion the sparse model estimates beside an estimated focal (none | k1: SIMPLE_RADIAL | k1k2: RADIAL); images and depth are re-undistorted with it before the maps
  retrack_fraction: 0.01  # where that distortion moves image points by more than this fraction of the half-diagonal, the images are undistorted with the model's camera and tracked again (synthetic room, 70 deg: at 1.4 % one pass left the focal +0.86 %, two +0.48 %; at 3.3 % +2.05 % and +0.73 %)
