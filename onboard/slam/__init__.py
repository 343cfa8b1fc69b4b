"""Gaussian-splatting SLAM beside the odometry: mapping keyframes tracked against and added to the Gaussian map
(``gaussian_slam.py``), offline in the frame's call or live in a mapping process (``live.py``)."""
