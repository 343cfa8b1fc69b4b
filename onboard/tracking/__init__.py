"""Gaussian-splatting tracking: a keyframe's pose optimised against the frozen Gaussian map (render + warp loss)."""
