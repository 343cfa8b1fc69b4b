"""Any stereo network exported to ONNX, run by onnxruntime (CUDA provider when present).

Model contract (what an exported IGEV, HITNet, CREStereo... must be wrapped to):

- inputs ``left`` and ``right``: float32 (1, C, H, W), C = 1 (gray) or 3 (RGB), values in [0, 1];
  H and W fixed by the model or dynamic;
- one output: the left image's disparity in pixels of the model's input, float32 (1, 1, H, W)
  or (1, H, W); values <= 0 or NaN mean "no match".

Images are resized to a fixed model size and the disparity scaled back to the image's width.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from ..config import StereoConfig
from ..geometry.camera import StereoCalibration
from .stereo import StereoDepth, to_gray
from ..errors import InputError


class OnnxStereo(StereoDepth):
    def __init__(self, cfg: StereoConfig, calibration: StereoCalibration, model_path: str | Path):
        super().__init__(cfg, calibration)
        model_path = Path(model_path)
        if not model_path.is_file():
            raise FileNotFoundError(f"{model_path}: stereo ONNX model not found")
        available = ort.get_available_providers()
        providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]
        try:
            self.session = ort.InferenceSession(str(model_path), providers=providers)
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise InputError(f"{model_path}: not a loadable ONNX model: {e}") from None
        inputs = {i.name: i for i in self.session.get_inputs()}
        if set(inputs) != {"left", "right"} or len(self.session.get_outputs()) != 1:
            raise InputError(f"{model_path}: expected inputs 'left', 'right' and one disparity output, got "
                             f"inputs {sorted(inputs)} and {len(self.session.get_outputs())} outputs")
        shape = inputs["left"].shape
        if len(shape) != 4 or shape[1] not in (1, 3):
            raise InputError(f"{model_path}: input 'left' must be (1, C, H, W) with C 1 or 3, got {shape}")
        self.channels = int(shape[1])
        self.model_hw = (shape[2], shape[3]) if all(isinstance(s, int) for s in shape[2:]) else None
        self.provider = self.session.get_providers()[0]

    def _tensor(self, img: np.ndarray) -> np.ndarray:
        img = to_gray(img) if self.channels == 1 else (img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2RGB))
        if self.model_hw is not None and img.shape[:2] != self.model_hw:
            img = cv2.resize(img, (self.model_hw[1], self.model_hw[0]), interpolation=cv2.INTER_AREA)
        x = img.astype(np.float32) / 255.0
        x = x[None, None] if x.ndim == 2 else x.transpose(2, 0, 1)[None]
        return np.ascontiguousarray(x)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        h, w = left.shape[:2]
        out = self.session.run(None, {"left": self._tensor(left), "right": self._tensor(right)})[0]
        disp = np.asarray(out, dtype=np.float32).reshape(out.shape[-2], out.shape[-1])
        if disp.shape != (h, w):
            scale = w / disp.shape[1]
            disp = cv2.resize(disp, (w, h), interpolation=cv2.INTER_NEAREST) * scale
        return disp
