"""JPEG encode/decode of camera frames (Pillow; its codec releases the GIL, so threads scale)."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image


def encode_jpeg(frame: np.ndarray, quality: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame, mode="RGB").save(buf, format="JPEG", quality=int(quality))
    return buf.getvalue()


def decode_jpeg(data: bytes | np.ndarray, where: str = "frame") -> np.ndarray:
    """(H, W, 3) uint8 RGB from JPEG bytes."""
    try:
        with Image.open(io.BytesIO(bytes(data))) as im:
            return np.asarray(im.convert("RGB"))
    except Exception as e:  # Pillow raises several types for broken data
        raise ValueError(f"{where}: cannot decode JPEG data ({type(e).__name__}: {e})") from None
