"""The configured stereo-depth backend."""
from __future__ import annotations

from pathlib import Path

from ..config import StereoConfig
from ..geometry.camera import StereoCalibration
from .onnx_stereo import OnnxStereo
from .sgbm import SgbmStereo
from .stereo import StereoDepth


def make_stereo_depth(cfg: StereoConfig, calibration: StereoCalibration, config_dir=None) -> StereoDepth:
    """The configured backend. ``config_dir`` resolves a relative ``onnx_model`` path."""
    if cfg.backend == "sgbm":
        return SgbmStereo(cfg, calibration)
    model = Path(cfg.onnx_model)
    if config_dir is not None and not model.is_absolute():
        model = Path(config_dir) / model
    return OnnxStereo(cfg, calibration, model)
