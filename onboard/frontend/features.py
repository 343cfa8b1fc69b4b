"""Learned local features on board: ALIKED keypoints/descriptors and LightGlue matching via onnxruntime.

The ONNX models are produced at set-up by ``models/export_features.py`` (its docstring gives the
input/output contracts). Keypoints are pixel (x, y) in the image they were detected in.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from onboard.config import FeatureConfig
from ..errors import InputError

REPO_MODELS = Path(__file__).resolve().parents[2] / "models"
COMPONENTS = ["map_c1", "map_c2", "map_c3", "map_c4"]


class ModelMissingError(InputError):
    """An ONNX model the front end needs is not on disk (set-up exports it)."""


@dataclass(frozen=True)
class DescriptorMap:
    """ALIKED's dense descriptor map of one image, held as its four components (see
    ``onboard.frontend.descriptor_map``); ``offset`` is the padding before the image's pixel (0, 0)."""

    components: tuple[np.ndarray, ...]
    offset: tuple[int, int]  # (x, y) in the padded grid
    padded_size: tuple[int, int]  # (width, height)
    scale: float = 1.0  # the map's grid is the image resized by this factor (``features.detect_scale``)

    def sample(self, points: np.ndarray) -> np.ndarray:
        """Descriptors at sub-pixel image points (P, 2) (x, y), full-resolution pixels -> (P, D) float32,
        bilinear, zero outside."""
        import torch

        with torch.no_grad():
            return self.sample_torch(torch.from_numpy(np.asarray(points, dtype=np.float32))).numpy()

    def sample_torch(self, points):
        """:meth:`sample` in torch, differentiable w.r.t. the points (P, 2) (a float tensor) -> (P, D)."""
        import torch

        from onboard.frontend.descriptor_map import sample_descriptors

        xy = (points + 0.5) * self.scale - 0.5 + torch.tensor(self.offset, dtype=points.dtype)
        comps = [torch.from_numpy(c) for c in self.components]
        return sample_descriptors(comps, xy, self.padded_size[1], self.padded_size[0])


@dataclass(frozen=True)
class Features:
    """Keypoints of one image.

    keypoints: (N, 2) float32 pixel (x, y); scores: (N,) float32 in (0, 1); descriptors: (N, D)
    float32, L2-normalised; descriptor_map: the dense map, when asked for.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    descriptor_map: DescriptorMap | None = None

    def __len__(self) -> int:
        return len(self.keypoints)

    def select(self, rows: np.ndarray) -> "Features":
        """The keypoints at ``rows`` (same image, same descriptor map)."""
        return Features(self.keypoints[rows], self.scores[rows], self.descriptors[rows], self.image_size,
                        self.descriptor_map)


@dataclass(frozen=True)
class Matches:
    """index0, index1: (M,) int indices into the two feature sets; scores: (M,) in (0, 1]."""

    index0: np.ndarray
    index1: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.index0)


def _from_detection_grid(points: np.ndarray, scale: float) -> np.ndarray:
    """The pixel of the image resized by ``scale`` -> full-resolution pixel (x, y) (pixel centres map to pixel
    centres, as cv2.resize does)."""
    return ((points + 0.5) / np.float32(scale) - 0.5).astype(np.float32)


def normalize_keypoints(keypoints: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N, 2) pixel (x, y) -> LightGlue's normalisation: centred, divided by half the longer side."""
    shift = np.array([width, height], dtype=np.float32) / 2
    return ((keypoints - shift) / (max(width, height) / 2)).astype(np.float32)


def mutual_matches(log_assignment: np.ndarray, threshold: float) -> Matches:
    """Mutual best matches of a (M + 1, N + 1) log assignment whose probability exceeds ``threshold``."""
    scores = log_assignment[:-1, :-1]
    if scores.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Matches(empty, empty, np.zeros(0, dtype=np.float32))
    best0 = scores.argmax(axis=1)
    best1 = scores.argmax(axis=0)
    index0 = np.arange(len(best0))
    probability = np.exp(scores[index0, best0])
    keep = (best1[best0] == index0) & (probability > threshold)
    return Matches(index0[keep], best0[keep], probability[keep].astype(np.float32))


def _session(path: Path, threads: int):
    import onnxruntime as ort

    if not path.is_file():
        raise ModelMissingError(f"{path} is missing: run ./setup.sh (it exports the models with "
                                "models/export_features.py)")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    providers = [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in ort.get_available_providers()]
    return ort.InferenceSession(str(path), options, providers=providers)


def _threads(threads: int) -> int:
    return threads if threads > 0 else min(2, os.cpu_count() or 1)


class AlikedExtractor:
    """ALIKED-n16 through onnxruntime: image -> :class:`Features` (at most ``cfg.max_keypoints``)."""

    def __init__(self, cfg: FeatureConfig, models_dir: Path = REPO_MODELS) -> None:
        self.cfg = cfg
        self.session = _session(models_dir / f"aliked-n16-k{cfg.max_keypoints}.onnx", _threads(cfg.threads))

    def extract(self, image: np.ndarray, with_descriptor_map: bool = False, scale: Optional[float] = None) -> Features:
        """image: (H, W) gray or (H, W, 3) RGB, uint8 or float in [0, 1], any size (resized by ``scale``, default
        ``cfg.detect_scale``, then padded to multiples of 32 by edge replication around the centre, as kornia
        does). Keypoints come back in the pixels of ``image``."""
        if image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected a (H, W) or (H, W, 3) image, got shape {image.shape}")
        full_height, full_width = image.shape[:2]
        scale = self.cfg.detect_scale if scale is None else scale
        if scale != 1.0:
            size = (max(1, round(full_width * scale)), max(1, round(full_height * scale)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        pixels = image.astype(np.float32) / 255.0 if image.dtype == np.uint8 else image.astype(np.float32)
        height, width = pixels.shape[:2]
        pad_h, pad_w = -height % 32, -width % 32
        top, left = pad_h // 2, pad_w // 2
        if pad_h or pad_w:
            pixels = np.pad(pixels, ((top, pad_h - top), (left, pad_w - left), (0, 0)), mode="edge")
        outputs = ["keypoints", "scores", "descriptors"] + (COMPONENTS if with_descriptor_map else [])
        got = self.session.run(outputs, {"image": np.ascontiguousarray(pixels.transpose(2, 0, 1)[None])})
        keypoints = got[0] - np.array([left, top], dtype=np.float32)
        keep = ((got[1] > self.cfg.min_score) & (keypoints[:, 0] >= 0) & (keypoints[:, 1] >= 0)
                & (keypoints[:, 0] <= width - 1) & (keypoints[:, 1] <= height - 1))
        keypoints = keypoints[keep]
        if scale != 1.0:
            keypoints = np.clip(_from_detection_grid(keypoints, scale), 0,
                                np.array([full_width - 1, full_height - 1], np.float32))
        descriptor_map = None
        if with_descriptor_map:
            descriptor_map = DescriptorMap(tuple(got[3:]), (left, top), (width + pad_w, height + pad_h), scale)
        return Features(keypoints, got[1][keep], got[2][keep], (full_width, full_height), descriptor_map)


class LightGlueMatcher:
    """LightGlue (ALIKED weights) through onnxruntime: two :class:`Features` -> :class:`Matches`."""

    def __init__(self, cfg: FeatureConfig, models_dir: Path = REPO_MODELS) -> None:
        self.cfg = cfg
        self.session = _session(models_dir / f"lightglue-aliked-L{cfg.lightglue_layers}.onnx", _threads(cfg.threads))

    def match(self, features0: Features, features1: Features) -> Matches:
        if len(features0) == 0 or len(features1) == 0:
            return mutual_matches(np.zeros((len(features0) + 1, len(features1) + 1), np.float32), 1.0)
        inputs = {
            "kpts0": normalize_keypoints(features0.keypoints, *features0.image_size)[None],
            "kpts1": normalize_keypoints(features1.keypoints, *features1.image_size)[None],
            "desc0": features0.descriptors[None],
            "desc1": features1.descriptors[None],
        }
        log_assignment = self.session.run(None, inputs)[0][0]
        return mutual_matches(log_assignment, self.cfg.match_threshold)
