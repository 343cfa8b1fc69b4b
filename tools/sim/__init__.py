"""Stereo flight simulator: ray-cast textured worlds along a trajectory (independent of the
project's Gaussian renderer, so that it is a true ground truth for it)."""
