"""Point-cloud readers, one function per format. Each returns an (N, 4) float32 array x, y, z, intensity.

The service (uploads) and the dataset readers (files on disk) use the same functions, so real KITTI data
and uploads go through one code path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class FormatError(ValueError):
    """The bytes are not a valid point cloud of the claimed format. ``code`` is a stable machine name."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


def read_kitti_bin(data: bytes | Path | str) -> np.ndarray:
    """KITTI Velodyne layout: little-endian float32 records of (x, y, z, reflectance)."""
    raw = Path(data).read_bytes() if isinstance(data, (str, Path)) else data
    if len(raw) % 16 != 0:
        raise FormatError("bad_kitti_bin", f"KITTI .bin size {len(raw)} bytes is not a multiple of 16 (4 float32)")
    return np.frombuffer(raw, dtype="<f4").reshape(-1, 4).astype(np.float32, copy=True)
