"""Compact blobs for the store: range images as centimetre uint16, column features as float16, both zlib'd.

Range images: 1 cm steps up to 655.34 m, empty pixels (-1) as 0. Re-embedding from a stored image therefore
sees ranges rounded to the nearest centimetre, far below any LiDAR's noise. Column features: float16 keeps
about three significant digits, plenty for the yaw cross-correlation they serve.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

CM_PER_M = 100.0
_MAX_CM = np.iinfo(np.uint16).max - 1
MAX_RANGE_M = _MAX_CM / CM_PER_M  # the farthest range a stored image can hold (655.34 m)
_EMPTY = 0
_ZLIB_LEVEL = 6
_HEADER = struct.Struct("<II")  # rows, columns


class CodecError(ValueError):
    """A stored or imported blob does not decode."""


def _pack(arr: np.ndarray) -> bytes:
    rows, cols = arr.shape
    return _HEADER.pack(rows, cols) + zlib.compress(arr.tobytes(), _ZLIB_LEVEL)


def _unpack(blob: bytes, dtype: str) -> np.ndarray:
    if len(blob) < _HEADER.size:
        raise CodecError("blob too short")
    rows, cols = _HEADER.unpack_from(blob)
    try:
        raw = zlib.decompress(blob[_HEADER.size:])
    except zlib.error as exc:
        raise CodecError(f"corrupt blob: {exc}") from exc
    if len(raw) != rows * cols * np.dtype(dtype).itemsize:
        raise CodecError(f"blob holds {len(raw)} bytes, its header says {rows}x{cols} {dtype}")
    return np.frombuffer(raw, dtype=dtype).reshape(rows, cols)


def blob_shape(blob: bytes) -> tuple[int, int]:
    """(rows, columns) from a blob's header, without decompressing it."""
    if len(blob) < _HEADER.size:
        raise CodecError("blob too short")
    rows, cols = _HEADER.unpack_from(blob)
    return int(rows), int(cols)


def encode_range_image(img: np.ndarray) -> bytes:
    img = np.asarray(img, dtype=np.float32)
    cm = np.where(img > 0, np.clip(np.rint(img * CM_PER_M), 1, _MAX_CM), _EMPTY).astype("<u2")
    return _pack(cm)


def decode_range_image(blob: bytes) -> np.ndarray:
    cm = _unpack(blob, "<u2")
    return np.where(cm > _EMPTY, cm.astype(np.float32) / CM_PER_M, np.float32(-1.0)).astype(np.float32)


def encode_features(feat: np.ndarray) -> bytes:
    """(C, W) float column features."""
    return _pack(np.asarray(feat, dtype="<f2"))


def decode_features(blob: bytes) -> np.ndarray:
    return _unpack(blob, "<f2").astype(np.float32)
