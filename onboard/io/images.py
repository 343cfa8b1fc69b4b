"""Reading and encoding image files with checks that name the file."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import DatasetError

_PNG_END = b"IEND\xaeB`\x82"


def decode_image(data: bytes, channels: int, what: str) -> np.ndarray:
    """Encoded PNG/JPEG bytes -> uint8 HxW (channels=1) or HxWx3 RGB (channels=3).

    A PNG without its end chunk (truncated) is rejected: OpenCV would return a partial image.
    ``what`` names the source in the error.
    """
    if data[:8] == b"\x89PNG\r\n\x1a\n" and not data.rstrip(b"\x00").endswith(_PNG_END):
        raise DatasetError(what, "truncated PNG (no IEND chunk)")
    flag = cv2.IMREAD_GRAYSCALE if channels == 1 else cv2.IMREAD_COLOR
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
    if img is None:
        raise DatasetError(what, "not a decodable image")
    return img if channels == 1 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_channels(data: bytes) -> int:
    """1 for an encoded gray image, 3 for color (1 when it cannot be decoded)."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    return 3 if img is not None and img.ndim == 3 else 1


def read_image(path: Path, channels: int) -> np.ndarray:
    """Read an image file; missing, truncated or undecodable files raise DatasetError naming it."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise DatasetError(path, f"cannot read image: {e.strerror}") from None
    return decode_image(data, channels, str(path))


def encode_png(img: np.ndarray, level: int = 1) -> bytes:
    """uint8 HxW or HxWx3 RGB -> PNG bytes (fast compression level by default)."""
    bgr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, level])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def write_image(path: Path, img: np.ndarray) -> None:
    Path(path).write_bytes(encode_png(img))
