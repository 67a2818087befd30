"""Scan Context ring keys of stored keyframes, for the re-ranking stage's ring-key term (model/rerank.py).

A ring key is 20 numbers computed from a keyframe's range image (``ScanContext.ring_keys``, about 1.5 ms
a scan: 73 ms for 50 in ``python -m bench.rerank``). Here the keys are computed from the candidates' images
the first time a keyframe is a re-ranking candidate and kept, by keyframe id, for the life of the process.
(Since session 10 the store and the map index also hold every keyframe's key, for the ring-key candidates;
taking the fusion's keys from there instead would make this cache unnecessary. Not done yet.) Keyframe
ids are never reused (SQLite AUTOINCREMENT) and a keyframe's image never changes, so an entry cannot go
stale; the cache is bounded (least recently used out first) so that it cannot grow without limit on a
huge map.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from model.range_image import LidarSpec


class RingKeyCache:
    """Ring keys by keyframe id, at most ``max_entries`` of them; safe to use from several threads."""

    def __init__(self, max_entries: int) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be positive, got {max_entries}")
        self.max_entries = max_entries
        self._keys: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.computed = 0  # keys computed so far (the rest were cache hits)

    def __len__(self) -> int:
        return len(self._keys)

    def keys_for(self, ids: list[int], images: list[np.ndarray], spec: LidarSpec) -> np.ndarray:
        """Ring keys ``[len(ids), rings]`` (float32) of the keyframes ``ids`` whose range images are
        ``images``."""
        from model.baselines.scan_context import ScanContext

        with self._lock:
            known = {kid: self._keys[kid] for kid in ids if kid in self._keys}
            for kid in known:
                self._keys.move_to_end(kid)
        missing = [i for i, kid in enumerate(ids) if kid not in known]
        if missing:
            fresh = ScanContext(spec).ring_keys(np.stack([images[i] for i in missing]))
            with self._lock:
                for i, key in zip(missing, fresh.astype(np.float32), strict=True):
                    key = key.copy()  # its own buffer, so evicting it frees it (~400 bytes per entry)
                    known[ids[i]] = key
                    self._keys[ids[i]] = key
                    self.computed += 1
                while len(self._keys) > self.max_entries:
                    self._keys.popitem(last=False)
        return np.stack([known[kid] for kid in ids])


def query_ring_key(image: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """The ring key of one range image ``[H, W]``."""
    from model.baselines.scan_context import ScanContext

    return ScanContext(spec).ring_keys(image[None])[0]
