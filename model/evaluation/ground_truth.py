"""Ground truth of the protocol: which database frames are true matches of a query (overlap or distance)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.evaluation.protocol import EvalConfig, database_of, path_lengths
from model.files import writer_tmp
from model.scan_cache import CachedSequence

MATCH_SEARCH_CHUNK: int = 16
"""Database frames examined per round, nearest first, when looking for a query's first true match."""
RANK_CHUNK: int = 4
"""Ranked candidates whose overlap is computed per round when looking for the first correct rank."""


@dataclass
class DistanceGroundTruth:
    """True match = within ``threshold`` metres (the JLU-style criterion)."""

    centres: np.ndarray
    threshold: float
    criterion: str = "distance"
    seconds: float = 0.0
    pairs_computed: int = 0

    def is_match(self, query: int, refs: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self.centres[refs] - self.centres[query], axis=1) <= self.threshold

    def has_match(self, query: int, database: np.ndarray) -> bool:
        return bool(self.is_match(query, database).any())

    def prepare(self, queries: list[tuple[int, np.ndarray]]) -> None:
        """Nothing to precompute for distances."""

    def save(self) -> None:
        """Nothing to keep."""


class OverlapGroundTruth:
    """True match = Over() > threshold, computed lazily and kept in a disk cache.

    Only the overlaps the protocol needs are computed: for "does the query count", its database frames
    nearest first until one exceeds the threshold; for "is rank k correct", the ranked frames in order until
    the first correct one (Recall@N needs nothing beyond it). Frames farther than ``limit`` metres count as 0.
    """

    criterion = "overlap"

    def __init__(self, seq: CachedSequence, config: EvalConfig, cache_dir: Path | None, device: str = "cpu",
                 progress: bool = True) -> None:
        from model.overlap import OverlapComputer, max_overlap_distance

        self.seq = seq
        self.threshold = config.overlap_threshold
        self.limit = (max_overlap_distance(seq.spec, config.delta) if config.max_pair_distance is None
                      else config.max_pair_distance)
        self.centres = seq.poses[:, :3, 3]
        self.computer = OverlapComputer(seq.spec, config.delta, device=device)
        self.progress = progress
        self.memo: dict[tuple[int, int], float] = {}
        self.matched: dict[int, bool] = {}
        self.seconds = 0.0
        self.pairs_computed = 0
        self.path = None
        if cache_dir is not None:
            import hashlib

            digest = hashlib.sha256(json.dumps({"spec": seq.spec.to_dict(), "delta": config.delta,
                                                "name": seq.name}, sort_keys=True).encode())
            digest.update(np.ascontiguousarray(seq.poses).tobytes())
            digest.update(np.asarray(seq.ranges[:: max(1, len(seq) // 16)], dtype=np.float32).tobytes())
            self.path = Path(cache_dir) / f"gt_overlap_{digest.hexdigest()[:20]}.npz"
            if self.path.exists():
                with np.load(self.path) as data:
                    keys = [tuple(p) for p in data["pairs"].tolist()]
                    self.memo = dict(zip(keys, data["values"].tolist(), strict=True))

    def _compute(self, pairs: list[tuple[int, int]]) -> None:
        todo = sorted({p for p in pairs if p not in self.memo})
        if not todo:
            return
        start = time.perf_counter()
        values = self.computer.pairs(self.seq.ranges, self.seq.poses, np.array(todo, dtype=np.int64))
        self.memo.update(zip(todo, values.tolist(), strict=True))
        self.seconds += time.perf_counter() - start
        self.pairs_computed += len(todo)

    def _near(self, query: int, refs: np.ndarray) -> np.ndarray:
        return np.linalg.norm(self.centres[refs] - self.centres[query], axis=1) <= self.limit

    def overlaps(self, query: int, refs: np.ndarray) -> np.ndarray:
        refs = np.asarray(refs, dtype=np.int64)
        near = self._near(query, refs)
        self._compute([(query, int(r)) for r in refs[near]])
        out = np.zeros(len(refs))
        out[near] = [self.memo[(query, int(r))] for r in refs[near]]
        return out

    def is_match(self, query: int, refs: np.ndarray) -> np.ndarray:
        return self.overlaps(query, refs) > self.threshold

    def prepare(self, queries: list[tuple[int, np.ndarray]]) -> None:
        """Decide for every (query, database) whether it counts, in rounds batched over all queries."""
        from tqdm import tqdm

        order: dict[int, np.ndarray] = {}
        for q, db in queries:
            if q in self.matched:
                continue
            near = db[self._near(q, db)]
            dist = np.linalg.norm(self.centres[near] - self.centres[q], axis=1)
            order[q] = near[np.argsort(dist, kind="stable")]
        pos = dict.fromkeys(order, 0)
        bar = tqdm(desc="ground truth", unit="query", total=len(order), disable=not self.progress)
        while order:
            batch = [(q, int(r)) for q, cand in order.items()
                     for r in cand[pos[q]:pos[q] + MATCH_SEARCH_CHUNK]]
            self._compute(batch)
            for q in list(order):
                chunk = order[q][pos[q]:pos[q] + MATCH_SEARCH_CHUNK]
                pos[q] += MATCH_SEARCH_CHUNK
                if any(self.memo[(q, int(r))] > self.threshold for r in chunk):
                    self.matched[q] = True
                elif pos[q] >= len(order[q]):
                    self.matched[q] = False
                else:
                    continue
                del order[q]
                bar.update(1)
        bar.close()

    def has_match(self, query: int, database: np.ndarray) -> bool:
        if query not in self.matched:
            self.prepare([(query, database)])
        return self.matched[query]

    def save(self) -> None:
        if self.path is None or not self.memo:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        keys = np.array(list(self.memo), dtype=np.int64).reshape(-1, 2)
        values = np.array(list(self.memo.values()), dtype=np.float32)
        tmp = writer_tmp(self.path)
        np.savez(tmp, pairs=keys, values=values)
        tmp.replace(self.path)


GroundTruth = DistanceGroundTruth | OverlapGroundTruth


def ground_truth(seq: CachedSequence, config: EvalConfig, cache_dir: Path | None, device: str = "cpu",
                 progress: bool = True) -> GroundTruth:
    """The criterion's ground truth, with every query's "does it count" decided up front."""
    if config.criterion == "distance":
        gt: GroundTruth = DistanceGroundTruth(seq.poses[:, :3, 3], config.distance_threshold)
    else:
        gt = OverlapGroundTruth(seq, config, cache_dir, device=device, progress=progress)
    path = path_lengths(seq.poses)
    gt.prepare([(i, db) for i in range(len(seq)) if len(db := database_of(i, config, path))])
    gt.save()
    return gt


def first_correct(gt: GroundTruth, query: int, ranked: np.ndarray) -> int:
    """Index of the first true match in ``ranked`` (-1 if none), examining candidates in order."""
    for lo in range(0, len(ranked), RANK_CHUNK):
        hits = np.nonzero(gt.is_match(query, ranked[lo:lo + RANK_CHUNK]))[0]
        if len(hits):
            return lo + int(hits[0])
    return -1
