"""Offboard (ground station) part of LSG-SLAM: loop closure, pose graph, map refinement, evaluation.

Imports `onboard`, never the reverse.
"""
