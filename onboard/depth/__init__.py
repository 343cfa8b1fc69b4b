"""Dense stereo depth from a rectified pair: OpenCV SGBM (default) or any ONNX stereo network.

    depth = make_stereo_depth(cfg.stereo, calibration).compute(left, right)
"""
from .stereo import DepthResult, SgbmStereo, StereoDepth, make_stereo_depth

__all__ = ["DepthResult", "SgbmStereo", "StereoDepth", "make_stereo_depth"]
