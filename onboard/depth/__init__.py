"""Dense stereo depth from a rectified pair: OpenCV SGBM (default) or any ONNX stereo network.

    depth = make_stereo_depth(cfg.stereo, calibration).compute(left, right)
"""
from .factory import make_stereo_depth
from .sgbm import SgbmStereo
from .stereo import DepthResult, StereoDepth

__all__ = ["DepthResult", "SgbmStereo", "StereoDepth", "make_stereo_depth"]
