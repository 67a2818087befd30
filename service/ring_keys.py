"""Scan Context ring key of a query, for the re-ranking stage (model/rerank.py).

A ring key is 20 numbers computed from a range image (``ScanContext.ring_keys``, about 1.5 ms a scan).
Every keyframe's key is computed once, at insert (or when an older store or an imported snapshot is first
indexed), kept in the store's ``keyframes.ring_key`` column and held by the map's index
(``MapIndex.ring_keys_of``), which is where the re-ranking stage reads the candidates' keys. Until session
11 a separate in-memory cache held a second copy of them.
"""

from __future__ import annotations

import numpy as np

from model.range_image import LidarSpec


def query_ring_key(image: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """The ring key of one range image ``[H, W]``."""
    from model.baselines.scan_context import ScanContext

    return ScanContext(spec).ring_keys(image[None])[0]
