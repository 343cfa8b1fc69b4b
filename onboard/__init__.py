"""Onboard (companion computer) part of LSG-SLAM: everything that flies.

Never imports `offboard`: the drone installs no offboard dependency.
"""
