# KITTI-style driving video: monocular, 10 Hz, large forward motion, wide 1226x370 frames.
input:
  target_area: 196608     # 1226x370 -> 800x240
tracking:
  warmup: 8
  filter_thresh: 2.4
  keyframe_thresh: 3.0
