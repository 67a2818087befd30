"""Pooled range images of a map's keyframes, kept between queries (the re-scoring's alignment inputs).

Each re-scored query aligns its range image with about 100 candidates' (``model.rerank.align_lateral``).
Without this cache every query reads those candidates' images from the store, decompresses them and pools
them (64 x 900 -> 16 x 450): in ``python -m bench.recognizer`` that was the ``read`` stage and most of
``align``, a quarter of the default query. A robot's successive queries meet mostly the same candidates, so
each map keeps the pooled images of the keyframes it aligned with last (``model.rerank.alignment_input``:
float32, ``H / ROW_POOL x W / COLUMN_POOL``, 28.8 KB at 64 x 900), least recently used out first. Pooling
one image or a stack gives the same floats (tests/test_keyframe_caches.py), so a held image gives the same
ranking as a freshly read one. A keyframe's range image never changes, so an entry stays valid until its
keyframe is deleted (keyframe ids are never reused).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from service.lru import KeyframeLru

Entry = tuple[tuple[int, int], np.ndarray]  # (range image shape, pooled image)


class AlignmentInputCache:
    """A bounded, thread-safe LRU of pooled range images by keyframe id, each with the shape of the range
    image it was pooled from (the re-scoring checks it against the query's); capacity 0 keeps none."""

    def __init__(self, capacity: int, row_pool: int, column_pool: int) -> None:
        if capacity < 0 or row_pool < 1 or column_pool < 1:
            raise ValueError(f"capacity must be >= 0 and the pooling >= 1, got {capacity}, {row_pool}, "
                             f"{column_pool}")
        self.capacity = capacity
        self.row_pool = row_pool
        self.column_pool = column_pool
        self._held: KeyframeLru[Entry] = KeyframeLru(capacity)

    def __len__(self) -> int:
        return len(self._held)

    @property
    def nbytes(self) -> int:
        """Bytes of the pooled images held."""
        return sum(pooled.nbytes for _, pooled in self._held.values())

    def get_many(self, keyframe_ids: Iterable[int]) -> dict[int, Entry]:
        """(range image shape, pooled image) held for those ids; the others are missing from the answer.
        The arrays are shared: read-only."""
        return self._held.get_many(keyframe_ids)

    def put_many(self, entries: dict[int, Entry]) -> None:
        """Hold these (range image shape, pooled image), dropping the least recently used beyond the
        capacity."""
        if self.capacity == 0:
            return
        frozen = {}
        for kid, (shape, pooled) in entries.items():
            pooled = np.array(pooled, dtype=np.float32)
            pooled.flags.writeable = False
            frozen[kid] = ((int(shape[0]), int(shape[1])), pooled)
        self._held.put_many(frozen)

    def discard(self, keyframe_ids: Iterable[int]) -> None:
        self._held.discard(keyframe_ids)

    def clear(self) -> None:
        self._held.clear()
