"""The baselines' scorers: Scan Context, Fast Histogram, M2DP, MapClosures (model/baselines)."""

from __future__ import annotations

import time

import numpy as np

from model.evaluation.protocol import EvalConfig, query_shifts, rolled
from model.scan_cache import CachedSequence

BASELINES = ("scan_context", "fast_histogram", "m2dp", "map_closures")
SCAN_CONTEXT_CANDIDATES: int = 25
"""Scan Context re-ranks this many ring-key nearest neighbours with its full distance (its paper uses 10)."""


class FastHistogramScorer:
    """Fast Histogram: similarity = -Wasserstein-1 distance, vectorised over the database."""

    def __init__(self, seq: CachedSequence, config: EvalConfig) -> None:
        from model.baselines.fast_histogram import FastHistogram

        self.name = "Fast Histogram"
        self.method = FastHistogram(seq.spec)
        # A histogram of ranges ignores yaw: rotated queries describe exactly the same, so no shifts here.
        start = time.perf_counter()
        hist = np.stack([self.method.describe(np.asarray(r, dtype=np.float32)) for r in seq.ranges])
        self.cdf = np.cumsum(hist, axis=1)
        self.encode_ms = (time.perf_counter() - start) / len(seq) * 1000
        self.bin_width = seq.spec.max_range / self.method.bins

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        return -np.abs(self.cdf[database] - self.cdf[query]).sum(axis=1) * self.bin_width


class ScanContextScorer:
    """Scan Context: ring-key nearest neighbours re-ranked by the column-shift distance (its paper's way)."""

    def __init__(self, seq: CachedSequence, config: EvalConfig, candidates: int = SCAN_CONTEXT_CANDIDATES,
                 progress: bool = True) -> None:
        from tqdm import tqdm

        from model.baselines.scan_context import ScanContext

        self.name = "Scan Context"
        self.method = ScanContext(seq.spec)
        self.candidates = candidates
        shifts = query_shifts(seq, config)
        n = len(seq)
        start = time.perf_counter()
        self.db = [self.method.describe(np.asarray(seq.ranges[i], dtype=np.float32))
                   for i in tqdm(range(n), desc="scan context", unit="scan", disable=not progress)]
        self.query = self.db if shifts is None else [
            self.method.describe(rolled(seq.ranges, shifts, np.array([i]))[0]) for i in range(n)]
        self.keys = np.stack([self.method.ring_key(g) for g in self.db])
        self.query_keys = np.stack([self.method.ring_key(g) for g in self.query])
        self.encode_ms = (time.perf_counter() - start) / n * 1000

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        key_dist = np.linalg.norm(self.keys[database] - self.query_keys[query], axis=1)
        # Frames outside the candidate set rank after every candidate, in ring-key order.
        out = -(2.0 + key_dist)
        top = np.argsort(key_dist, kind="stable")[: self.candidates]
        out[top] = [-self.method.distance(self.query[query], self.db[database[k]]) for k in top]
        return out

    def yaw_many(self, pairs: np.ndarray) -> np.ndarray:
        return np.array([self.method.relative_yaw(self.query[q], self.db[r]) for q, r in pairs])



class M2DPScorer:
    """M2DP (package ``m2dp``): similarity = -Euclidean distance of the 192-d descriptors, vectorised."""

    def __init__(self, seq: CachedSequence, config: EvalConfig, progress: bool = True) -> None:
        from tqdm import tqdm

        from model.baselines.m2dp import M2DPDescriptor

        self.name = "M2DP"
        self.method = M2DPDescriptor(seq.spec)
        shifts = query_shifts(seq, config)
        n = len(seq)
        start = time.perf_counter()
        self.db = np.stack([self.method.describe(np.asarray(seq.ranges[i], dtype=np.float32))
                            for i in tqdm(range(n), desc="m2dp", unit="scan", disable=not progress)])
        self.query = self.db if shifts is None else np.stack([
            self.method.describe(rolled(seq.ranges, shifts, np.array([i]))[0]) for i in range(n)])
        self.encode_ms = (time.perf_counter() - start) / n * 1000 / (1 if shifts is None else 2)

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        return -np.linalg.norm(self.db[database] - self.query[query], axis=1)


class MapClosuresScorer:
    """MapClosures (package ``map-closures``) on local maps of ``window`` frames aggregated with the
    ground-truth poses (model/baselines/map_closures.py says exactly how).

    All frames are fed to the package once, in order; query ``i`` keeps the candidates among frames ``< i``
    with their inlier counts. ``scores`` ranks the protocol's database by inliers; non-candidates rank after
    every candidate, in a fixed random order (seeded), so only Recall@1 and the PR curve are the method's own.
    ``yaw_many`` reads the yaw of the package's reference-to-query transform.
    """

    def __init__(self, seq: CachedSequence, config: EvalConfig, window: int | None = None,
                 progress: bool = True) -> None:
        from tqdm import tqdm

        from model.baselines.map_closures import WINDOW, LocalMapBuilder, MapClosuresDatabase

        if config.rotate_queries:
            raise ValueError("map_closures does not support --rotate-queries (each local map is both a "
                             "query and a database entry of the package)")
        window = WINDOW if window is None else window
        if window > max(1, config.exclusion):
            raise ValueError(f"map_closures window ({window}) must not exceed the exclusion window")
        self.name = "MapClosures"
        self.window = window
        builder = LocalMapBuilder(seq.ranges, seq.poses, seq.spec, window=window)
        database = MapClosuresDatabase()
        n = len(seq)
        start = time.perf_counter()
        self.candidates: list[dict[int, tuple[int, np.ndarray]]] = [
            database.add_and_match(i, builder.local_map(i))
            for i in tqdm(range(n), desc="map closures", unit="map", disable=not progress)]
        self.encode_ms = (time.perf_counter() - start) / n * 1000
        self.tie_break = np.random.default_rng(config.seed).uniform(0.0, 0.5, n)

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        out = self.tie_break[database] - 1.0
        cand = self.candidates[query]
        if cand:
            ids = np.array(list(cand), dtype=np.int64)
            inliers = np.array([cand[j][0] for j in ids], dtype=np.float64)
            pos = np.searchsorted(database, ids)  # the database is sorted (frame indices)
            ok = (pos < len(database)) & (database[np.minimum(pos, len(database) - 1)] == ids)
            out[pos[ok]] = inliers[ok] + self.tie_break[ids[ok]]
        return out

    def yaw_many(self, pairs: np.ndarray) -> np.ndarray:
        from model.baselines.map_closures import pose_yaw_deg

        out = np.full(len(pairs), np.nan)
        for k, (q, r) in enumerate(pairs):
            if int(r) in self.candidates[int(q)]:
                out[k] = pose_yaw_deg(self.candidates[int(q)][int(r)][1])
        return out


def check_baselines(baselines: list[str]) -> None:
    """ValueError for an unknown name, ImportError (naming the pip command) for a missing package.

    "map_closures:N" sets the local-map window to N frames (default ``map_closures.WINDOW``).
    """
    for name in baselines:
        base, sep, arg = name.partition(":")
        if base not in BASELINES or (sep and (base != "map_closures" or not arg.isdigit() or int(arg) < 1)):
            raise ValueError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)} "
                             "(map_closures:N sets its local-map window to N frames)")
        if base == "m2dp":
            from model.baselines.m2dp import load_m2dp

            load_m2dp()
        elif base == "map_closures":
            from model.baselines.map_closures import load_package

            load_package()
