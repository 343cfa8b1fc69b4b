"""Rigid-body geometry, pinhole cameras and stereo rectification (OpenCV camera frame)."""
