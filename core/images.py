"""RGB images encoded as the files the inspection site shows: one encoder for an image made
now and one kept from pose verification, so both give the same bytes."""

from __future__ import annotations

import cv2
import numpy as np

JPEG_QUALITY = 75  # a 360-query site stays under ~200 MB


def encode(image: np.ndarray, suffix: str) -> bytes:
    """`image` (RGB, or grey) as the bytes of a `suffix` file: ".jpg" (photos, at
    JPEG_QUALITY) or ".png" (maps, lossless)."""
    array = np.ascontiguousarray(image)
    if array.ndim == 3:
        array = cv2.cvtColor(array, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if suffix == ".jpg" else []
    ok, buffer = cv2.imencode(suffix, array, params)
    if not ok:
        raise ValueError(f"cannot encode an image of shape {array.shape} as {suffix}")
    return buffer.tobytes()
