"""Bird's-eye-view grids of a map's keyframes, kept between queries (model/bev.py).

The BEV term of the re-ranking registers the query onto the occupancy grid of each re-ranked candidate.
Building a candidate's grid from its stored range image is about half of that term's time
(``python -m bench.rerank``: 0.49x / 0.41x with every grid held at 50 / 75 candidates), and a robot's
successive queries meet mostly the same candidates, so each map keeps the grids of the keyframes it used
last: one bit per cell (``cells**2 / 8`` bytes each, 450 at the default 60 x 60), least recently used out
first. A grid depends only on the keyframe's range image, which never changes, so an entry stays valid
until its keyframe is deleted (keyframe ids are never reused).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from service.lru import KeyframeLru


class BevGridCache:
    """A bounded, thread-safe LRU of binary ``[cells, cells]`` grids by keyframe id; capacity 0 keeps none."""

    def __init__(self, capacity: int, cells: int) -> None:
        if capacity < 0 or cells < 1:
            raise ValueError(f"capacity must be >= 0 and cells >= 1, got {capacity}, {cells}")
        self.capacity = capacity
        self.cells = cells
        self._packed: KeyframeLru[np.ndarray] = KeyframeLru(capacity)

    def __len__(self) -> int:
        return len(self._packed)

    def get_many(self, keyframe_ids: Iterable[int]) -> dict[int, np.ndarray]:
        """The float32 grids held for those ids (the others are missing from the answer)."""
        found = self._packed.get_many(keyframe_ids)
        size = self.cells * self.cells
        return {kid: np.unpackbits(p, count=size).reshape(self.cells, self.cells).astype(np.float32)
                for kid, p in found.items()}

    def put_many(self, grids: dict[int, np.ndarray]) -> None:
        """Hold these grids (any value > 0 is an occupied cell), dropping the least recently used beyond
        the capacity."""
        if self.capacity == 0:
            return
        for kid, g in grids.items():
            if np.shape(g) != (self.cells, self.cells):
                raise ValueError(f"grid of keyframe {kid} has shape {np.shape(g)}, want {self.cells}^2")
        self._packed.put_many({kid: np.packbits(np.asarray(g).reshape(-1) > 0) for kid, g in grids.items()})

    def discard(self, keyframe_ids: Iterable[int]) -> None:
        self._packed.discard(keyframe_ids)

    def clear(self) -> None:
        self._packed.clear()
