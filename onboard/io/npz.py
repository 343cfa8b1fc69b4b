"""Plain-array archives (``.npz``) as bytes: written uncompressed, read with ``allow_pickle=False`` (a file or a message
from outside the process is data, never code)."""

from __future__ import annotations

import io
import zipfile

import numpy as np


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """The arrays as an uncompressed ``.npz`` archive."""
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def read_npz(data: bytes) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` archive; ValueError saying why when the bytes are not one (or hold an object
    array, which would need pickle)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise ValueError(str(e) or type(e).__name__) from None
