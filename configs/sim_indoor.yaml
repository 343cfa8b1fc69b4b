# Simulated EuRoC-like drone flight: the real EuRoC V1_02 ground-truth trajectory (IMU frame,
# brought to the left camera with the real cam0 T_BS) inside a procedural textured room, seen by a
# 640x480 grayscale stereo rig with EuRoC's 0.11 m baseline at 20 Hz.
extends: euroc.yaml
rig:
  name: sim-indoor
  width: 640
  height: 480
  fx: 380.0
  fy: 380.0
  cx: 319.5
  cy: 239.5
sim:
  world: indoor
  seed: 0
  trajectory:
    kind: file
    path: ../tools/sim/trajectories/V102_groundtruth_50hz.csv
    format: euroc
    start_s: 0.0
    num_frames: 400
    T_traj_cam:
      - [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975]
      - [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768]
      - [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949]
      - [0.0, 0.0, 0.0, 1.0]
  sensor:
    noise_sigma: 1.5
    exposure_variation: 0.05
  image_format: png
