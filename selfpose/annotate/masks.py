"""Masks stored inside Parquet tables as PNG bytes (small, immutable with the table)."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray


def encode_mask(mask: NDArray[np.bool_]) -> bytes:
    """(H, W) bool -> PNG bytes (0/255 uint8)."""
    ok, buf = cv2.imencode(".png", np.asarray(mask, dtype=np.uint8) * 255)
    if not ok:
        raise ValueError("mask PNG encoding failed")
    return buf.tobytes()


def decode_mask(data: bytes) -> NDArray[np.bool_]:
    """PNG bytes -> (H, W) bool."""
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("mask PNG decoding failed")
    return img > 127
