# Simulated KITTI-like drive: the real KITTI odometry 00 ground-truth path, through a procedural
# street world (road, sidewalks, buildings with posters, poles, sky), seen by a 640x480 RGB
# stereo rig with KITTI's 0.54 m baseline.
extends: kitti.yaml
rig:
  name: sim-urban
  width: 640
  height: 480
  fx: 400.0
  fy: 400.0
  cx: 319.5
  cy: 239.5
  channels: 3
sim:
  world: urban
  seed: 0
  trajectory:
    kind: file
    path: ../tools/sim/trajectories/KITTI_00_gt.txt
    times_path: ../tools/sim/trajectories/KITTI_00_gt_times.txt
    format: kitti
    camera_height_m: 1.65
    num_frames: 300
  sensor:
    noise_sigma: 1.0
    exposure_variation: 0.0
    motion_blur_samples: 1
  image_format: png
