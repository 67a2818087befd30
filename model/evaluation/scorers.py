"""The network's scorers: CCTNet's descriptor alone, and the recogniser (model/recognition) over it.

``RecognizerScorer`` drives the service's own ``Recognizer`` over in-memory adapters
(``model.recognition.memory``): the database frames as the service's store keeps them, searched like its
index, so the order it scores is the order the service answers with.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from model.evaluation.protocol import EvalConfig, query_shifts, rolled
from model.recognition import Query, Recognizer, RecognizerConfig
from model.recognition.memory import MemoryIndex, MemorySource
from model.scan_cache import CachedSequence

ENCODE_BATCH: int = 32


class NetworkScorer:
    """A trained network (``model.checkpoint.LoadedModel``): cosine similarity mapped by Eq. (11)."""

    def __init__(self, model: Any, seq: CachedSequence, config: EvalConfig, name: str | None = None,
                 progress: bool = True) -> None:
        from tqdm import tqdm

        self.model = model
        self.name = name or model.name
        self.seq = seq
        self.shifts = query_shifts(seq, config)
        n = len(seq)
        start = time.perf_counter()
        self.db = np.zeros((n, model.config.output_dim), dtype=np.float32)
        self.query = self.db if self.shifts is None else np.zeros_like(self.db)
        for lo in tqdm(range(0, n, ENCODE_BATCH), desc=f"encode {self.name}", unit="batch",
                       disable=not progress):
            ids = np.arange(lo, min(n, lo + ENCODE_BATCH))
            self.db[ids] = model.encode(np.asarray(seq.ranges[ids], dtype=np.float32))[0]
            if self.shifts is not None:
                self.query[ids] = model.encode(rolled(seq.ranges, self.shifts, ids))[0]
        self.encode_ms = (time.perf_counter() - start) / n * 1000 / (1 if self.shifts is None else 2)

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        return 0.5 * (self.db[database] @ self.query[query] + 1.0)

    def yaw_many(self, pairs: np.ndarray) -> np.ndarray:
        """Relative yaw (degrees) of (query, reference) pairs from the column features."""
        from model.yaw import estimate_yaw

        out = np.zeros(len(pairs))
        for lo in range(0, len(pairs), ENCODE_BATCH // 2):
            chunk = pairs[lo:lo + ENCODE_BATCH // 2]
            fq = self.model.encode(rolled(self.seq.ranges, self.shifts, chunk[:, 0]))[1]
            fr = self.model.encode(np.asarray(self.seq.ranges[chunk[:, 1]], dtype=np.float32))[1]
            out[lo:lo + len(chunk)] = [estimate_yaw(a, b)[0] for a, b in zip(fq, fr, strict=True)]
        return out


class RecognizerScorer:
    """The recogniser of ``config`` on a ``NetworkScorer``'s descriptors: each query is answered by
    ``Recognizer.recognize`` with ``k`` = the protocol's depth over a ``MemoryIndex`` of its database; frames
    it does not return rank after its hits in the descriptor's order (none at the service's depths). The
    yaw of a hit is the recogniser's (re-scored), or the column features' (``NetworkScorer.yaw_many``)."""

    def __init__(self, base: NetworkScorer, config: RecognizerConfig, name: str) -> None:
        self.base = base
        self.config = config
        self.name = name
        self.seq = base.seq
        self.shifts = base.shifts
        self.encode_ms = base.encode_ms
        self.recognizer = Recognizer(config)
        self.source = MemorySource(self.seq.ranges, self.seq.poses, self.seq.spec)
        uses_keys = config.reranks and (config.ring_key_candidates > 0 or config.ring_key_weight > 0)
        self.ring_keys = self.source.all_ring_keys() if uses_keys else None
        self._yaw: dict[tuple[int, int], float] = {}
        self.verified: dict[int, list] = {}  # query -> its verified hits (model/evaluation/closures.py)

    def query(self, query: int) -> Query:
        image = rolled(self.seq.ranges, self.shifts, np.array([query]))[0]
        return Query(image, self.base.query[query], self.seq.spec)

    def rank(self, query: int, database: np.ndarray, depth: int) -> tuple[np.ndarray, float]:
        found = self.recognizer.recognize(self.query(query), depth, MemoryIndex(self.base.db, database,
                                                                                self.ring_keys),
                                          self.source, yaw=False)
        for m in found.matches[:1]:
            self._yaw[(query, m.keyframe_id)] = m.yaw_deg
        if self.config.verify_top > 0:
            self.verified[query] = [m for m in found.matches if m.verification is not None]
        top = self.positions(query, database, [m.keyframe_id for m in found.matches], depth)
        return top, found.confidence

    def positions(self, query: int, database: np.ndarray, ids: list[int], depth: int) -> np.ndarray:
        """The ``depth`` best positions in the (sorted) ``database``: the hits ``ids`` in their order, then
        the frames they leave out in the descriptor's order."""
        top = np.searchsorted(database, np.asarray(ids, dtype=np.int64))
        if len(top) < depth:
            scores = np.asarray(self.base.scores(query, database), dtype=np.float64)
            scores[top] = -np.inf
            rest = np.argsort(-scores, kind="stable")[:depth - len(top)]
            top = np.concatenate([top, rest])
        return top[:depth]

    def yaw_many(self, pairs: np.ndarray) -> np.ndarray:
        """The recogniser's yaw of each (query, top hit) pair it ranked, else the column features'."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        out = np.array([self._yaw.get((int(q), int(r)), np.nan) for q, r in pairs])
        missing = ~np.isfinite(out)
        if missing.any():
            out[missing] = self.base.yaw_many(pairs[missing])
        return out
