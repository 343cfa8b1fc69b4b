"""Onboard front end: features, prior pose, stereo odometry."""
