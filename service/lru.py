"""A bounded, thread-safe least-recently-used map by keyframe id: what the per-map caches of derived
keyframe data (service/bev_cache.py, service/alignment_cache.py) hold their entries in.

Entries are derived from a keyframe's range image, which never changes, so an entry stays valid until its
keyframe is deleted (``discard``; keyframe ids are never reused). Capacity 0 keeps nothing.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterable
from typing import Generic, TypeVar

V = TypeVar("V")


class KeyframeLru(Generic[V]):
    def __init__(self, capacity: int) -> None:
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}")
        self.capacity = capacity
        self._held: OrderedDict[int, V] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._held)

    def values(self) -> list[V]:
        with self._lock:
            return list(self._held.values())

    def get_many(self, keyframe_ids: Iterable[int]) -> dict[int, V]:
        """The entries held for those ids, each marked as just used; the others are missing."""
        with self._lock:
            found = {}
            for kid in keyframe_ids:
                entry = self._held.get(kid)
                if entry is not None:
                    self._held.move_to_end(kid)
                    found[kid] = entry
            return found

    def put_many(self, entries: dict[int, V]) -> None:
        """Hold these, dropping the least recently used beyond the capacity."""
        if self.capacity == 0:
            return
        with self._lock:
            for kid, entry in entries.items():
                self._held[kid] = entry
                self._held.move_to_end(kid)
            while len(self._held) > self.capacity:
                self._held.popitem(last=False)

    def discard(self, keyframe_ids: Iterable[int]) -> None:
        with self._lock:
            for kid in keyframe_ids:
                self._held.pop(kid, None)

    def clear(self) -> None:
        with self._lock:
            self._held.clear()
