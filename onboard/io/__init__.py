"""Datasets, flight logs and trajectory files: readers yield :class:`~onboard.io.frames.StereoFrame`."""
