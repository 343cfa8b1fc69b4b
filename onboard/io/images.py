"""Reading and encoding image files with checks that name the file."""
from __future__ import annotations

import struct
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .errors import DatasetError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"
MAX_PIXELS = 1 << 26  # 67 M pixels (8192 x 8192): a larger image is refused before it is decoded


def png_size(data: bytes) -> Optional[tuple[int, int]]:
    """(width, height) from a PNG's IHDR chunk without decoding it; None if ``data`` is no PNG with an IHDR."""
    if len(data) < 24 or data[:8] != PNG_SIGNATURE or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


def decode_image(data: bytes, channels: int, what: str, size: Optional[tuple[int, int]] = None) -> np.ndarray:
    """Encoded PNG/JPEG bytes -> uint8 HxW (channels=1) or HxWx3 RGB (channels=3).

    Rejected with a :class:`DatasetError` naming ``what``: empty data, a PNG without its end chunk (truncated:
    OpenCV would return a partial image), a PNG whose header claims another size than ``size`` (width, height) or
    more than ``MAX_PIXELS`` (checked before decoding, so a forged header costs nothing), anything OpenCV cannot
    decode, and a decoded image of another size than ``size``.
    """
    if len(data) == 0:
        raise DatasetError(what, "empty image (0 bytes)")
    claimed = png_size(data)
    if claimed is not None:
        if size is not None and claimed != tuple(size):
            raise DatasetError(what, f"PNG header says {claimed[0]}x{claimed[1]}, expected {size[0]}x{size[1]}")
        if claimed[0] * claimed[1] > MAX_PIXELS:
            raise DatasetError(what, f"PNG header says {claimed[0]}x{claimed[1]}, more than {MAX_PIXELS} pixels")
    if data[:8] == PNG_SIGNATURE and not data.rstrip(b"\x00").endswith(_PNG_END):
        raise DatasetError(what, "truncated PNG (no IEND chunk)")
    flag = cv2.IMREAD_GRAYSCALE if channels == 1 else cv2.IMREAD_COLOR
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flag)
    except cv2.error as e:  # OpenCV's own checks (sizes, corrupt streams) raise rather than return None
        raise DatasetError(what, f"not a decodable image ({str(e).strip().splitlines()[-1]})") from None
    if img is None:
        raise DatasetError(what, "not a decodable image")
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise DatasetError(what, f"decoded {img.shape[1]}x{img.shape[0]}, expected {size[0]}x{size[1]}")
    return img if channels == 1 else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_channels(data: bytes) -> int:
    """1 for an encoded gray image, 3 for color (1 when it cannot be decoded)."""
    try:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if len(data) else None
    except cv2.error:
        img = None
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
