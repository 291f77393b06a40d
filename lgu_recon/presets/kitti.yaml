# KITTI-style driving video: monocular, 10 Hz, large forward motion, wide 1226x370 frames.
input:
  target_area: 196608     # 1226x370 -> 800x240
tracking:
  warmup: 8
  filter_thresh: 2.4
  keyframe_thresh: 3.0
matcher:
  classical:
    scale: 0.5            # flow at 400x120: 3x faster; ATE 0.32 m vs 0.30 m at full resolution (KITTI 07, 160 frames)
