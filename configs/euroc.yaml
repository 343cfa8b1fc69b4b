# EuRoC MAV drone rig (VI-Sensor, grayscale, 20 Hz), after rectification of cam0/cam1 with their
# sensor.yaml calibration (alpha 0): what EurocReader yields for V1_01.
rig:
  name: euroc-mav
  width: 752
  height: 480
  fx: 436.2443
  fy: 436.2443
  cx: 364.4412
  cy: 256.9517
  baseline_m: 0.1101
  channels: 1
  rate_hz: 20.0
  # The VI-sensor's mounting on the EuRoC MAV: the left camera in the body (FRD) frame, camera 19.1 deg
  # down and rolled 2.9 deg, 6 cm left of and 2.5 cm below the IMU (the body's origin). Measured from
  # V1_02's first ground-truth pose (the MAV standing level before take-off) and the sensor's T_BS.
  T_body_cam:
    - [0.017606, -0.327298, 0.944757, -0.000316]
    - [0.998556, 0.053714, -0.000000, -0.064017]
    - [-0.050747, 0.943393, 0.327771, 0.025484]
    - [0.0, 0.0, 0.0, 1.0]
stereo:
  max_depth_m: 30.0
  num_disparities: 64
tracking:
  frame_interval: 5
# A submap's memory grows with its mapping keyframes (~1.2 MB each at render_scale 0.5): indoors they come every
# 0.3 m, so 30 m holds ~100 of them; the paper found no effect of the length on accuracy.
submap:
  length_m: 30.0
# Offboard loop closure: a drone indoors comes back to a place within seconds, not minutes as a car does.
loop:
  exclude_recent_s: 10.0
