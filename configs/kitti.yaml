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
submap:
  length_m: 150.0
