"""A stored range image as an 8-bit greyscale PNG, for the map viewer (service/ui/).

Written here with zlib rather than through an imaging library: a greyscale PNG is a signature and three
chunks, and the service needs nothing else of one. Near is bright, far is dark, an empty pixel is black.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BRIGHTEST = 255
DARKEST_RETURN = 40  # the grey of a return at max_range: still apart from the black of an empty pixel
_ZLIB_LEVEL = 6
_GREY_8BIT = (8, 0, 0, 0, 0)  # bit depth, colour type 0 (greyscale), compression, filter, interlace


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def grey_png(pixels: np.ndarray) -> bytes:
    """``[H, W]`` uint8 -> PNG bytes."""
    pixels = np.ascontiguousarray(pixels, dtype=np.uint8)
    if pixels.ndim != 2 or 0 in pixels.shape:
        raise ValueError(f"need a non-empty [H, W] image, got shape {pixels.shape}")
    height, width = pixels.shape
    rows = np.hstack([np.zeros((height, 1), dtype=np.uint8), pixels])  # filter type 0 on every row
    return (PNG_SIGNATURE + _chunk(b"IHDR", struct.pack(">II5B", width, height, *_GREY_8BIT))
            + _chunk(b"IDAT", zlib.compress(rows.tobytes(), _ZLIB_LEVEL)) + _chunk(b"IEND", b""))


def range_image_png(image: np.ndarray, max_range: float) -> bytes:
    """A range image (metres, -1 or 0 for no return) as greyscale: ``BRIGHTEST`` at 0 m falling linearly to
    ``DARKEST_RETURN`` at ``max_range``, 0 where the pixel holds no return."""
    image = np.asarray(image, dtype=np.float32)
    valid = image > 0
    near = 1.0 - np.clip(image / max_range, 0.0, 1.0)
    grey = DARKEST_RETURN + near * (BRIGHTEST - DARKEST_RETURN)
    return grey_png(np.where(valid, np.rint(grey), 0).astype(np.uint8))
