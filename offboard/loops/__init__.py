"""Offboard loop closure: the flight's keyframes as one sequence, place recognition, loop verification and the
render-based loop constraint."""
