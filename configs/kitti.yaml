# KITTI odometry car rig (grayscale cameras 0/1, sequence 00 calibration). Readers of KITTI
# folders take the calibration from calib.txt; this file holds the rig for live use and the
# paper's settings for KITTI.
rig:
  name: kitti-car
  width: 1241
  height: 376
  fx: 718.856
  fy: 718.856
  cx: 607.1928
  cy: 185.2157
  baseline_m: 0.5372
  channels: 1
  rate_hz: 10.0
  # Forward-looking camera in the vehicle body frame (FRD): body x = camera z, y = x, z = y.
  T_body_cam:
    - [0.0, 0.0, 1.0, 0.0]
    - [1.0, 0.0, 0.0, 0.0]
    - [0.0, 1.0, 0.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
stereo:
  max_depth_m: 30.0
  num_disparities: 128
tracking:
  frame_interval: 2
# Submaps of 150 m: ~50 mapping keyframes at 3 m (the paper: 100-200 m, no effect on accuracy).
submap:
  length_m: 150.0
# Driving at 10 Hz: the near road moves tens of pixels per frame and KLT keeps only the farther
# points, so frames track on fewer points and keyframes are made every 2 m
# (python -m tools.bench.odometry: urban drift 0.47 % on 300 frames with these, 0.51 % with the
# drone defaults at a third of the frame rate). A 15 px KLT window follows the road's perspective
# change better than 21 px: on the urban flight's 1000 frames 311 keyframes instead of 381, drift
# 0.96 % instead of 1.13 %, ATE 0.95 m instead of 1.92 m (11 px: 297 keyframes, 1.27 %, 1.61 m).
odometry:
  min_tracked: 40
  min_tracked_ratio: 0.1
  max_translation_m: 2.0
  klt_window_px: 15
# Mapping keyframes: a car at ~8 m/s covers in 0.4 s what the drone covers in 0.3 s at 0.75 m/s; on 2 CPU cores a
# mapping keyframe costs ~4 s, so every 3 m (the paper tracks every 2nd frame, ~1.6 m, on a GPU).
gs:
  keyframe_translation_m: 3.0
