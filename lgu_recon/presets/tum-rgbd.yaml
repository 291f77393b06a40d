# Hand-held RGB-D (TUM RGB-D / ETH3D style, 640x480 at 30 Hz; also the shipped synthetic example):
# depth/ + depth.txt beside rgb/, depth PNGs in 1/5000 m. DROID-SLAM's ETH3D RGB-D settings.
input:
  depth_scale: 5000.0
tracking:
  warmup: 8
  filter_thresh: 2.0
  keyframe_thresh: 3.5
  frontend_thresh: 16.0
  frontend_window: 16
  frontend_radius: 1
  frontend_nms: 0
  beta: 0.5
backend:
  thresh: 22.0
