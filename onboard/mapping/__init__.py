"""Gaussian mapping on the mapping keyframes: their render-scale views, seeding, the keyframe window, the
optimisation of the Gaussians (poses frozen) and pruning."""
