"""Per-request stage timings (decode, encode, search, rerank), reported in every scan response."""

from __future__ import annotations

import time

from service.schemas import Timings

MS = 1000.0


class Clock:
    """Per-request stage timings in milliseconds."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.stages = {"decode": 0.0, "encode": 0.0, "search": 0.0, "rerank": 0.0}
        self._last = self.start

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.stages[stage] += (now - self._last) * MS
        self._last = now

    def timings(self) -> Timings:
        return Timings(decode_ms=self.stages["decode"], encode_ms=self.stages["encode"],
                       search_ms=self.stages["search"], rerank_ms=self.stages["rerank"],
                       total_ms=(time.perf_counter() - self.start) * MS)
