"""Continuous submaps on disk: the flight folder's format (``format``), the keyframe database (``keyframes``) and the
store that writes closed submaps within a disk budget (``store``)."""
