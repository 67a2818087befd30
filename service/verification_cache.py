"""Keyframes' prepared registration clouds, kept between queries (model/recognition/verification.py).

Verifying a hit registers the query's scan onto the keyframe's by GICP; preparing the keyframe's clouds
(unprojecting its stored range image, two voxel grids, a covariance per point, two k-d trees) was the
largest single cost of the default query (``python -m bench.recognizer --profile 40``:
``small_gicp.preprocess_points``, six clouds a query: the query's and five keyframes'). A robot's successive
queries verify mostly the same keyframes near it, so each map keeps the prepared clouds of the keyframes it
verified last, least recently used out first. The clouds are built by the same deterministic code from the
same stored image, so a held one registers exactly as a fresh one (tests/test_keyframe_caches.py). A
keyframe's range image never changes: an entry stays valid until its keyframe is deleted (ids are never
reused). Each entry holds a few thousand points with their covariances and two k-d trees, over 1 MiB of
resident memory at 64 x 900 (``python -m bench.recognizer``, ``cache_memory``; docs/benchmarks.md,
section 7), so the capacity is small.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable, Iterable
from typing import Any


class VerificationCloudCache:
    """A bounded, thread-safe LRU keyed by (recogniser config, keyframe id); capacity 0 keeps none. The
    mapping the verifier uses (``get``, item assignment)."""

    def __init__(self, capacity: int) -> None:
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}")
        self.capacity = capacity
        self._held: OrderedDict[tuple[Hashable, int], Any] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._held)

    def get(self, key: tuple[Hashable, int]) -> Any | None:
        with self._lock:
            value = self._held.get(key)
            if value is not None:
                self._held.move_to_end(key)
            return value

    def __setitem__(self, key: tuple[Hashable, int], value: Any) -> None:
        if self.capacity == 0:
            return
        with self._lock:
            self._held[key] = value
            self._held.move_to_end(key)
            while len(self._held) > self.capacity:
                self._held.popitem(last=False)

    def discard(self, keyframe_ids: Iterable[int]) -> None:
        drop = set(keyframe_ids)
        with self._lock:
            for key in [key for key in self._held if key[1] in drop]:
                del self._held[key]

    def clear(self) -> None:
        with self._lock:
            self._held.clear()
