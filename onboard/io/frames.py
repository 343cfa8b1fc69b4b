"""The stereo-frame type every reader yields, and the reader interface."""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from ..geometry.camera import StereoCalibration
from .errors import SkipLog


@dataclass
class StereoFrame:
    """One rectified stereo pair.

    left, right: uint8 HxW (gray) or HxWx3 (RGB), already rectified.
    T_world_cam: ground-truth pose (4, 4) of the rectified left camera, when the data has one.
    depth: ground-truth z-depth of the left image (float32 HxW, meters, 0 = invalid), simulator only.
    """

    index: int
    stamp_ns: int
    left: np.ndarray
    right: np.ndarray
    calibration: StereoCalibration
    T_world_cam: Optional[np.ndarray] = None
    depth: Optional[np.ndarray] = None


class StereoSequence(abc.ABC):
    """A readable stereo sequence: ``calibration``, ``len()``, iteration in time order.

    Frames that cannot be read (missing or corrupt image, unmatched stamp) are skipped and
    counted in ``skipped``; input that makes the whole sequence unreadable raises DatasetError.
    """

    calibration: StereoCalibration
    channels: int

    def __init__(self) -> None:
        self.skipped = SkipLog()

    @abc.abstractmethod
    def __len__(self) -> int:
        """Number of frames listed (some may still be skipped while iterating)."""

    @abc.abstractmethod
    def __iter__(self) -> Iterator[StereoFrame]:
        """Frames in increasing stamp order."""
