"""Which odometry keyframes become mapping keyframes: motion since the last mapping keyframe (so that mapping can
keep up on a few cores)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from ..geometry.se3 import inverse, rotation_angle_deg


class MappingKeyframeSelector:
    """A keyframe maps when the camera moved ``translation_m`` or turned ``rotation_deg`` from the last mapping
    keyframe (odometry poses), or the odometry re-initialised since (its reset counter changed); the first one maps."""

    def __init__(self, translation_m: float, rotation_deg: float) -> None:
        self.translation_m = translation_m
        self.rotation_deg = rotation_deg
        self._last: Optional[tuple[np.ndarray, int]] = None

    def select(self, T_world_cam: np.ndarray, reset_counter: int) -> bool:
        """Whether the keyframe at ``T_world_cam`` maps (if so, it becomes the reference)."""
        if self._last is not None:
            T_last, resets = self._last
            step = inverse(T_last) @ T_world_cam
            if resets == reset_counter and np.linalg.norm(step[:3, 3]) < self.translation_m and \
                    rotation_angle_deg(step[:3, :3]) < self.rotation_deg:
                return False
        self._last = (np.asarray(T_world_cam, np.float64).copy(), reset_counter)
        return True
