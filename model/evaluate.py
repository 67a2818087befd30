"""Place-recognition evaluation in the protocol of OverlapTransformer's KITTI 00 test.

For every frame ``i`` of a sequence, the database is the earlier frames outside an exclusion window,
``j < i - exclusion`` (100 frames by default). A database frame is a true match when its ground-truth
overlap with the query (Eq. 10) exceeds 0.3, or, with ``criterion="distance"``, when it lies within 4 m.
A query *counts* for Recall@N when its database holds at least one true match; every query with a
non-empty database takes part in the precision-recall curve (a confident wrong top-1 on a query with no
revisit is a false positive). Methods are compared on exactly the same queries and databases.

A method is a :class:`Scorer`: ``scores(i, db) -> similarity of query i to each database frame`` (higher =
more similar) and, optionally, ``yaw(i, j)`` for the relative-yaw error of correct top-1 matches.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from model import metrics
from model.files import writer_tmp
from model.overlap import DEFAULT_DELTA
from model.scan_cache import CachedSequence

CRITERIA = ("overlap", "distance")
ENCODE_BATCH: int = 32
BASELINES = ("scan_context", "fast_histogram", "m2dp", "map_closures")
SCAN_CONTEXT_CANDIDATES: int = 25
"""Scan Context re-ranks this many ring-key nearest neighbours with its full distance (its paper uses 10)."""
# Re-ranked candidates score this plus their alignment peak (in [-1, 1]); descriptor scores lie in [0, 1].
RERANK_OFFSET: float = 3.0
# With a place separation, the re-ranked candidates kept as distinct places (model.rerank.distinct_kept) score
# this much more than the suppressed ones, so they come first; far above any spread of the fused scores.
DISTINCT_OFFSET: float = 1000.0


@dataclass(frozen=True)
class EvalConfig:
    """The protocol's knobs.

    Args:
        exclusion: database frames must be more than this many frames before the query.
        criterion: "overlap" (Over() > overlap_threshold) or "distance" (within distance_threshold m).
        max_pair_distance: frames farther apart than this (m) count as overlap 0 without computing it.
            None = the exact bound 2 * max_range + delta. The default, 80 m, was measured on the val split
            (HDL-64E, 64x900): of 200 random pairs at 80-120 m none exceeded 0.3 (max 0.17), of 200 at
            60-80 m one did (0.301), while at 30-40 m 79 % did (flat ground overlaps from afar).
        top_n: AR@1..top_n are reported.
        rotate_queries: roll every query range image by a random number of columns (random yaw).
        seed: seed of the random query rotations.
    """

    exclusion: int = 100
    criterion: str = "overlap"
    overlap_threshold: float = 0.3
    distance_threshold: float = 4.0
    delta: float = DEFAULT_DELTA
    max_pair_distance: float | None = 80.0
    top_n: int = 10
    rotate_queries: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {self.criterion!r}")
        if self.exclusion < 0 or self.top_n < 1:
            raise ValueError("exclusion must be >= 0 and top_n >= 1")


class Scorer(Protocol):
    name: str

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        """Similarity of query frame ``query`` to each frame index in ``database`` (higher = closer)."""
        ...


def query_shifts(seq: CachedSequence, config: EvalConfig) -> np.ndarray | None:
    """Random column shifts for the query images (random yaw), or None when queries are not rotated."""
    if not config.rotate_queries:
        return None
    return np.random.default_rng(config.seed).integers(0, seq.spec.width, len(seq))


def _rolled(images: np.ndarray, shifts: np.ndarray | None, ids: np.ndarray) -> np.ndarray:
    batch = np.asarray(images[ids], dtype=np.float32)
    if shifts is None:
        return batch
    return np.stack([np.roll(img, int(s), axis=1) for img, s in zip(batch, shifts[ids], strict=True)])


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
        self.db = np.zeros((n, model.config.descriptor_dim), dtype=np.float32)
        self.query = self.db if self.shifts is None else np.zeros_like(self.db)
        for lo in tqdm(range(0, n, ENCODE_BATCH), desc=f"encode {self.name}", unit="batch",
                       disable=not progress):
            ids = np.arange(lo, min(n, lo + ENCODE_BATCH))
            self.db[ids] = model.encode(np.asarray(seq.ranges[ids], dtype=np.float32))[0]
            if self.shifts is not None:
                self.query[ids] = model.encode(_rolled(seq.ranges, self.shifts, ids))[0]
        self.encode_ms = (time.perf_counter() - start) / n * 1000 / (1 if self.shifts is None else 2)

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        return 0.5 * (self.db[database] @ self.query[query] + 1.0)

    def yaw_many(self, pairs: np.ndarray) -> np.ndarray:
        """Relative yaw (degrees) of (query, reference) pairs from the column features."""
        from model.yaw import estimate_yaw

        out = np.zeros(len(pairs))
        for lo in range(0, len(pairs), ENCODE_BATCH // 2):
            chunk = pairs[lo:lo + ENCODE_BATCH // 2]
            fq = self.model.encode(_rolled(self.seq.ranges, self.shifts, chunk[:, 0]))[1]
            fr = self.model.encode(np.asarray(self.seq.ranges[chunk[:, 1]], dtype=np.float32))[1]
            out[lo:lo + len(chunk)] = [estimate_yaw(a, b)[0] for a, b in zip(fq, fr, strict=True)]
        return out


def separated_scores(scores: np.ndarray, positions: np.ndarray, separation_m: float) -> np.ndarray:
    """Re-ranking ``scores`` whose best-first order is ``rerank.distinct_places``' over those ``positions``:
    the kept candidates gain ``DISTINCT_OFFSET``, so each keeps its score relative to the others of its kind
    and the best stays best (a query's top-1 moves by the same constant as every other query's). A
    separation of 0 or less returns the scores unchanged."""
    from model.rerank import distinct_kept, rerank_order

    if separation_m <= 0:
        return np.asarray(scores, dtype=np.float64)
    order = rerank_order(scores)
    kept = np.zeros(len(scores), dtype=bool)
    kept[order[distinct_kept(positions[order], separation_m)]] = True
    return np.asarray(scores, dtype=np.float64) + np.where(kept, DISTINCT_OFFSET, 0.0)


def nearest_swapped(scores: np.ndarray, top: np.ndarray, candidate_poses: np.ndarray, shift_m: np.ndarray,
                    tolerance_m: float, relative_yaw_deg: np.ndarray | None = None,
                    heading_tolerance_deg: float | None = None) -> np.ndarray:
    """``scores`` with the best of the re-ranked positions ``top`` and ``rerank.nearest_agreeing``'s
    candidate swapped (the service's ``nearest_first``): of the candidates whose BEV registrations
    (``shift_m``, ``[len(top), 2]``; poses ``[len(top), 4, 4]``) place the query within ``tolerance_m`` of
    where the best one's does (and, with ``heading_tolerance_deg``, turn it alike by their
    ``relative_yaw_deg``), the one standing nearest there takes the best score."""
    from model.bev import placed_query_heading_deg, placed_query_xy
    from model.rerank import nearest_agreeing

    if len(top) < 2:
        return scores
    placed = placed_query_xy(candidate_poses, shift_m)
    headings = (None if heading_tolerance_deg is None
                else placed_query_heading_deg(candidate_poses, np.asarray(relative_yaw_deg)))
    best = int(np.argmax(scores[top]))
    chosen = nearest_agreeing(best, np.asarray(candidate_poses)[:, :2, 3], placed, tolerance_m, headings,
                              heading_tolerance_deg)
    out = np.array(scores, dtype=np.float64)
    out[top[best]], out[top[chosen]] = scores[top[chosen]], scores[top[best]]
    return out


def fuse_terms(terms: dict[str, np.ndarray], ring_key_weight: float, descriptor_weight: float,
               bev_weight: float, verify_weight: float = 0.0) -> np.ndarray:
    """The second stage's score of each candidate from ``RerankScorer.candidate_terms``: the alignment,
    less the weighted ring-key distance (``rerank.fused_score``), plus the weighted descriptor similarity,
    BEV score and verified overlap (``rerank.with_descriptor``, ``rerank.with_bev``,
    ``rerank.with_verified``); a term that is absent counts as off."""
    from model.rerank import fused_score, with_bev, with_descriptor, with_verified

    score = np.asarray(terms["alignment"], dtype=np.float64)
    if "ring_key_distance" in terms:
        score = fused_score(score, terms["ring_key_distance"], weight=ring_key_weight)
    if descriptor_weight and "descriptor" in terms:
        score = with_descriptor(score, terms["descriptor"], descriptor_weight)
    if bev_weight and "bev" in terms:
        score = with_bev(score, terms["bev"], bev_weight)
    if verify_weight and "verified" in terms:
        score = with_verified(score, terms["verified"], verify_weight)
    return score


class RerankScorer:
    """A ``NetworkScorer`` whose best ``candidates`` frames are re-ordered by range-image alignment
    (model/rerank.py): they score ``RERANK_OFFSET`` + the alignment peak, the rest keep their descriptor
    score, so every re-ranked candidate stays above every other frame. The yaw comes from the alignment."""

    def __init__(self, base: NetworkScorer, candidates: int, ring_key: bool = False,
                 lateral_offsets_m: tuple[float, ...] = (0.0,), lateral_penalty: float = 0.0,
                 ring_key_candidates: int = 0, descriptor_weight: float = 0.0, bev_weight: float = 0.0,
                 bev_config: Any = None, yaw_switch_deg: float | None = None,
                 place_separation_m: float = 0.0, candidate_separation_m: float = 0.0,
                 ring_key_separation_m: float = 0.0, nearest_tolerance_m: float = 0.0,
                 nearest_heading_tolerance_deg: float | None = None, verify_weight: float = 0.0) -> None:
        if nearest_tolerance_m < 0 or (nearest_tolerance_m > 0 and not bev_weight):
            raise ValueError(f"nearest_tolerance_m must be >= 0 and needs the BEV term, got "
                             f"{nearest_tolerance_m} with bev_weight {bev_weight}")
        if verify_weight < 0 or (verify_weight > 0 and not bev_weight):
            raise ValueError(f"verify_weight must be >= 0 and needs the BEV term (its pose), got "
                             f"{verify_weight} with bev_weight {bev_weight}")
        if candidates < 1 or min(ring_key_candidates, descriptor_weight, bev_weight, place_separation_m,
                                 candidate_separation_m, ring_key_separation_m) < 0:
            raise ValueError(f"candidates must be >= 1, ring_key_candidates, descriptor_weight, bev_weight, "
                             f"place_separation_m, candidate_separation_m and ring_key_separation_m >= 0, "
                             f"got {candidates}, {ring_key_candidates}, {descriptor_weight}, {bev_weight}, "
                             f"{place_separation_m}, {candidate_separation_m}, {ring_key_separation_m}")
        self.base = base
        self.candidates = candidates
        self.lateral_offsets_m = tuple(lateral_offsets_m)  # ``rerank.align_lateral``; (0,) = ``align``
        self.lateral_penalty = lateral_penalty
        # also re-rank the frames nearest by ring key (Scan Context's candidate stage) that the descriptor
        # did not bring in
        self.ring_key_candidates = ring_key_candidates
        self.fuse_ring_key = ring_key
        self.descriptor_weight = descriptor_weight  # ``rerank.with_descriptor``
        self.bev_weight = bev_weight  # ``rerank.with_bev``: + weight * the BEV score (model/bev.py)
        self.bev_config = bev_config
        # ``rerank.with_verified``: + weight * Over() of raised pixels under the BEV pose (model/verify.py)
        self.verify_weight = verify_weight
        if yaw_switch_deg is None:
            from model.rerank import YAW_SWITCH_DEG

            yaw_switch_deg = YAW_SWITCH_DEG
        self.yaw_switch_deg = yaw_switch_deg  # ``rerank.combined_yaw``, when bev_weight > 0
        self._bev_grids: dict[int, np.ndarray] = {}  # database frames' grids, built when first needed
        # ``rerank.distinct_places``: candidates within this many metres (database poses) of a better one
        # come after every kept one; 0 = off
        self.place_separation_m = place_separation_m
        # the descriptor's candidates as distinct places too: ``rerank.distinct_places`` with this radius over
        # its best CANDIDATE_POOL_FACTOR x candidates, the first ``candidates`` of that order; 0 = off
        self.candidate_separation_m = candidate_separation_m
        # the same for the ring-key candidates: over the CANDIDATE_POOL_FACTOR x ring_key_candidates nearest
        self.ring_key_separation_m = ring_key_separation_m
        # ``nearest_swapped``: the top spot goes to the nearest agreeing candidate
        # (``rerank.nearest_agreeing``)
        self.nearest_tolerance_m = nearest_tolerance_m
        self.nearest_heading_tolerance_deg = nearest_heading_tolerance_deg  # and the heading, when not None
        lateral = "+lateral" if self.lateral_offsets_m != (0.0,) else ""
        by_key = f"+{ring_key_candidates} by ring key" if ring_key_candidates else ""
        descriptor = f"+descriptor {descriptor_weight:g}" if descriptor_weight else ""
        bev = f"+bev {bev_weight:g}" if bev_weight else ""
        bev += f"+verified {verify_weight:g}" if verify_weight else ""
        distinct = f"+places {place_separation_m:g} m" if place_separation_m else ""
        distinct += f"+distinct candidates {candidate_separation_m:g} m" if candidate_separation_m else ""
        if ring_key_separation_m:
            distinct += f"+distinct ring-key candidates {ring_key_separation_m:g} m"
        if nearest_tolerance_m:
            distinct += f"+nearest agreeing {nearest_tolerance_m:g} m"
            if nearest_heading_tolerance_deg is not None:
                distinct += f" / {nearest_heading_tolerance_deg:g} deg"
        self.name = (f"{base.name} + align{'+ring key' if ring_key else ''}{lateral}{descriptor}{bev}"
                     f"{distinct}@{candidates}{by_key}")
        self.seq = base.seq
        self.shifts = base.shifts
        self.encode_ms = base.encode_ms
        self.ring_keys: np.ndarray | None = None  # database frames as stored
        self.query_ring_keys: np.ndarray | None = None  # queries as scored (rolled with --rotate-queries)
        if ring_key or ring_key_candidates:  # ``rerank.fused_score``, the ring-key candidates
            self.ring_keys = self._ring_keys(None)
            self.query_ring_keys = self.ring_keys if self.shifts is None else self._ring_keys(self.shifts)

    def _ring_keys(self, shifts: np.ndarray | None) -> np.ndarray:
        from model.baselines.scan_context import ScanContext

        method = ScanContext(self.seq.spec)
        ids = np.arange(len(self.seq))
        return np.concatenate([method.ring_keys(_rolled(self.seq.ranges, shifts, ids[lo:lo + ENCODE_BATCH]))
                               for lo in range(0, len(ids), ENCODE_BATCH)])

    def _query_image(self, query: int) -> np.ndarray:
        return _rolled(self.seq.ranges, self.shifts, np.array([query]))[0]

    def _align(self, query_image: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Yaws and ordering scores (the alignment peak, less the lateral penalty) of the candidates."""
        from model.rerank import align_lateral, penalised

        yaw, peak, offset = align_lateral(query_image, candidates, self.seq.spec, self.lateral_offsets_m,
                                          self.lateral_penalty)
        return yaw, penalised(peak, offset, self.lateral_penalty)

    def candidate_positions(self, query: int, database: np.ndarray,
                            descriptor_scores: np.ndarray) -> np.ndarray:
        """Positions in ``database`` (scored ``descriptor_scores``) of the frames that are re-ranked: the
        descriptor's best ``candidates``, then the ``ring_key_candidates`` nearest by ring key that are not
        among them."""
        k = min(self.candidates, len(descriptor_scores))
        if k == 0:
            return np.zeros(0, dtype=np.int64)
        top = self._distinct_best(database, descriptor_scores, k, self.candidate_separation_m)
        if self.ring_key_candidates and self.ring_keys is not None and self.query_ring_keys is not None:
            key_distance = np.linalg.norm(self.ring_keys[database] - self.query_ring_keys[query], axis=1)
            r = min(self.ring_key_candidates, len(database))
            by_key = self._distinct_best(database, -key_distance, r, self.ring_key_separation_m)
            top = np.concatenate([top, np.setdiff1d(by_key, top)])
        return top

    def _distinct_best(self, database: np.ndarray, scores: np.ndarray, k: int, separation_m: float
                       ) -> np.ndarray:
        """Positions of the best ``k`` of ``scores`` (higher is better); with ``separation_m`` > 0 the
        first ``k`` of ``rerank.distinct_places`` over the best ``CANDIDATE_POOL_FACTOR * k``."""
        if separation_m <= 0:
            return np.argpartition(-scores, k - 1)[:k]
        from model.rerank import CANDIDATE_POOL_FACTOR, distinct_places

        pool_size = min(len(scores), k * CANDIDATE_POOL_FACTOR)
        pool = np.argpartition(-scores, pool_size - 1)[:pool_size]
        pool = pool[np.argsort(-scores[pool], kind="stable")]
        return pool[distinct_places(self.seq.poses[database[pool], :3, 3], separation_m)[:k]]

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        scores = np.asarray(self.base.scores(query, database), dtype=np.float64).copy()
        top = self.candidate_positions(query, database, scores)
        if len(top) == 0:
            return scores
        from model.rerank import RING_KEY_WEIGHT

        terms = self.candidate_terms(query, database, top, scores)
        alignment = fuse_terms(terms, RING_KEY_WEIGHT, self.descriptor_weight, self.bev_weight,
                               self.verify_weight)
        if self.place_separation_m:
            positions = self.seq.poses[database[top], :3, 3]
            alignment = separated_scores(alignment, positions, self.place_separation_m)
        scores[top] = RERANK_OFFSET + alignment
        if self.nearest_tolerance_m:
            scores = nearest_swapped(scores, top, self.seq.poses[database[top]], terms["bev_shift_m"],
                                     self.nearest_tolerance_m, terms["bev_yaw_deg"],
                                     self.nearest_heading_tolerance_deg)
        return scores

    def candidate_scores(self, query: int, database: np.ndarray, top: np.ndarray,
                         descriptor_scores: np.ndarray) -> np.ndarray:
        """The re-ranking score of each candidate ``database[top]`` (alignment, then the ring-key,
        descriptor and BEV terms that are on), before the place separation. Each candidate's score depends
        on it and the query alone, not on the other candidates."""
        from model.rerank import RING_KEY_WEIGHT

        return fuse_terms(self.candidate_terms(query, database, top, descriptor_scores), RING_KEY_WEIGHT,
                          self.descriptor_weight, self.bev_weight, self.verify_weight)

    def candidate_terms(self, query: int, database: np.ndarray, top: np.ndarray,
                        descriptor_scores: np.ndarray) -> dict[str, np.ndarray]:
        """The terms ``fuse_terms`` adds up, per candidate: ``alignment`` (the peak less the lateral penalty),
        and where the scorer uses them ``ring_key_distance``, ``descriptor`` (its similarity), ``bev`` and
        ``verified`` (``model.verify.verified_overlaps`` under the BEV pose)."""
        candidates = np.asarray(self.seq.ranges[database[top]])
        _, alignment = self._align(self._query_image(query), candidates)
        terms = {"alignment": alignment}
        if self.fuse_ring_key and self.ring_keys is not None and self.query_ring_keys is not None:
            terms["ring_key_distance"] = np.linalg.norm(
                self.ring_keys[database[top]] - self.query_ring_keys[query], axis=1)
        if self.descriptor_weight:
            terms["descriptor"] = np.asarray(descriptor_scores, dtype=np.float64)[top]
        if self.bev_weight:
            match = self.bev_match(query, database[top])
            terms["bev"], terms["bev_shift_m"] = match.score, match.shift_m
            terms["bev_yaw_deg"] = match.relative_yaw_deg
            if self.verify_weight:
                from model.verify import verified_overlaps

                terms["verified"] = verified_overlaps(self._query_image(query), candidates, match,
                                                      self.seq.spec)
        return terms

    def bev_match(self, query: int, frames: np.ndarray) -> Any:
        """BEV registration (``model.bev.register``) of the query as scored against each frame."""
        from model.bev import BevConfig, occupancy, raised_points, register

        config = self.bev_config or BevConfig()
        for frame in frames:
            if int(frame) not in self._bev_grids:
                image = np.asarray(self.seq.ranges[int(frame)])
                self._bev_grids[int(frame)] = occupancy(raised_points(image, self.seq.spec, config.raised_m),
                                                        config)
        grids = np.stack([self._bev_grids[int(f)] for f in frames]) if len(frames) else np.zeros((0, 1, 1))
        query_points = raised_points(self._query_image(query), self.seq.spec, config.raised_m)
        return register(query_points, grids, config)

    def yaw_many(self, pairs: np.ndarray) -> np.ndarray:
        """Yaw of each (query, reference) pair; each query's views are built once for all its references."""
        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        out = np.zeros(len(pairs))
        for query in np.unique(pairs[:, 0]):
            rows = np.nonzero(pairs[:, 0] == query)[0]
            references = np.asarray(self.seq.ranges[pairs[rows, 1]])
            out[rows] = self._align(self._query_image(int(query)), references)[0]
            if self.bev_weight:  # the service's yaw: BEV's where it disagrees with the alignment's
                from model.rerank import combined_yaw

                bev_yaw = self.bev_match(int(query), pairs[rows, 1]).relative_yaw_deg
                out[rows] = combined_yaw(out[rows], bev_yaw, self.yaw_switch_deg)
        return out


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
            self.method.describe(_rolled(seq.ranges, shifts, np.array([i]))[0]) for i in range(n)]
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
            self.method.describe(_rolled(seq.ranges, shifts, np.array([i]))[0]) for i in range(n)])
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
    gt.prepare([(i, np.arange(0, i - config.exclusion)) for i in range(config.exclusion + 1, len(seq))])
    gt.save()
    return gt


def first_correct(gt: GroundTruth, query: int, ranked: np.ndarray) -> int:
    """Index of the first true match in ``ranked`` (-1 if none), examining candidates in order."""
    for lo in range(0, len(ranked), RANK_CHUNK):
        hits = np.nonzero(gt.is_match(query, ranked[lo:lo + RANK_CHUNK]))[0]
        if len(hits):
            return lo + int(hits[0])
    return -1


@dataclass
class MethodResult:
    """Everything one method scored on one evaluation (JSON-friendly via ``summary``)."""

    name: str
    recall_at_1: float
    recall_at_1pct: float
    ar: list[float]
    f1_max: float
    queries_with_match: int
    queries_evaluated: int
    recall_at_1pct_sequence: float = math.nan
    yaw_error_mean_deg: float | None = None
    yaw_error_median_deg: float | None = None
    encode_ms_per_scan: float | None = None
    search_ms_per_query: float | None = None
    pr_precision: list[float] = field(default_factory=list)
    pr_recall: list[float] = field(default_factory=list)
    top1: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        data = asdict(self)
        for key in ("pr_precision", "pr_recall", "top1"):
            data.pop(key)
        return data


def evaluate_scorer(scorer: Scorer, seq: CachedSequence, gt: GroundTruth, config: EvalConfig,
                    with_yaw: bool = True) -> MethodResult:
    """Run the protocol for one method on one sequence."""
    n = len(seq)
    rows_correct: list[np.ndarray] = []
    db_sizes: list[int] = []
    top1_score, top1_ok, has_match, top1_rows = [], [], [], []
    search_seconds = 0.0
    sequence_count = int(metrics.top_percent_count(n))
    for i in range(n):
        db = np.arange(0, max(0, i - config.exclusion))
        if len(db) == 0:
            continue
        start = time.perf_counter()
        scores = np.asarray(scorer.scores(i, db), dtype=np.float64)
        depth = int(min(len(db), max(config.top_n, sequence_count, metrics.top_percent_count(len(db)))))
        top = np.argpartition(-scores, depth - 1)[:depth] if depth < len(db) else np.arange(len(db))
        top = top[np.argsort(-scores[top], kind="stable")]
        search_seconds += time.perf_counter() - start
        ranked = db[top]
        matched = gt.has_match(i, db)
        hit = first_correct(gt, i, ranked) if matched else -1
        correct = np.zeros(len(ranked), dtype=bool)
        if hit >= 0:
            correct[hit] = True
        top1_score.append(scores[top[0]])
        top1_ok.append(bool(correct[0]))
        has_match.append(matched)
        top1_rows.append({"query": i, "match": int(ranked[0]), "correct": bool(correct[0]),
                          "has_match": matched, "score": float(scores[top[0]])})
        if matched:
            padded = np.zeros(max(config.top_n, depth), dtype=bool)
            padded[: len(correct)] = correct
            rows_correct.append(padded)
            db_sizes.append(len(db))
    search_ms = search_seconds / max(1, len(top1_rows)) * 1000
    gt.save()
    width = max([config.top_n, sequence_count, *(len(r) for r in rows_correct)])
    correct_mat = np.zeros((len(rows_correct), width), dtype=bool)
    for k, row in enumerate(rows_correct):
        correct_mat[k, : len(row)] = row
    pr = metrics.precision_recall(np.array(top1_score), np.array(top1_ok), np.array(has_match))
    result = MethodResult(
        name=scorer.name,
        recall_at_1=metrics.recall_at_n(correct_mat, 1) if len(correct_mat) else float("nan"),
        recall_at_1pct=metrics.recall_at_percent(correct_mat, np.array(db_sizes)) if len(correct_mat)
        else float("nan"),
        recall_at_1pct_sequence=metrics.recall_at_sequence_percent(correct_mat, n) if len(correct_mat)
        else float("nan"),
        ar=metrics.recall_curve(correct_mat, config.top_n).tolist() if len(correct_mat) else [],
        f1_max=pr.f1_max,
        queries_with_match=len(rows_correct),
        queries_evaluated=len(top1_rows),
        encode_ms_per_scan=getattr(scorer, "encode_ms", None),
        search_ms_per_query=search_ms,
        pr_precision=pr.precision.tolist(),
        pr_recall=pr.recall.tolist(),
        top1=top1_rows,
    )
    yaw_fn = getattr(scorer, "yaw_many", None)
    good = np.array([(r["query"], r["match"]) for r in top1_rows if r["correct"]], dtype=np.int64)
    if with_yaw and yaw_fn is not None and len(good):
        try:
            estimated = yaw_fn(good)
        except ImportError:
            estimated = None
        if estimated is not None:
            shifts = query_shifts(seq, config)
            true = metrics.relative_yaw_deg(seq.poses[good[:, 0]], seq.poses[good[:, 1]])
            if shifts is not None:
                # Rolling the query image by +s columns turns its cloud by -s columns' worth of yaw.
                true = metrics.wrap_degrees(true - shifts[good[:, 0]] * seq.spec.column_deg)
            err = metrics.yaw_errors(estimated, true)
            err = err[np.isfinite(err)]  # a method may give no yaw for some pairs (MapClosures: NaN)
            if len(err):
                result.yaw_error_mean_deg = float(err.mean())
                result.yaw_error_median_deg = float(np.median(err))
    return result


MOVABLE_BINS: int = 3


def movable_breakdown(results: list[MethodResult], seq: CachedSequence,
                      bins: int = MOVABLE_BINS) -> dict[str, Any] | None:
    """Recall@1 of each method over query groups of rising movable-object load (simulator sidecar).

    The load of a query is the share of its points that hit movable objects (``movable_points / points``
    of ``sim_meta.json``); the counted queries are split into ``bins`` equal-count groups. None without
    the sidecar.
    """
    frames = seq.meta.get("frames", {}) if seq.meta else {}
    if "movable_points" not in frames or "points" not in frames or not results:
        return None
    load = np.asarray(frames["movable_points"], dtype=np.float64) / np.maximum(
        1.0, np.asarray(frames["points"], dtype=np.float64))
    counted = [r for r in results[0].top1 if r["has_match"]]
    if len(counted) < bins:
        return None
    queries = np.array([r["query"] for r in counted])
    edges = np.quantile(load[queries], np.linspace(0, 1, bins + 1))
    group = np.clip(np.searchsorted(edges, load[queries], side="right") - 1, 0, bins - 1)
    out: dict[str, Any] = {"edges_movable_share": edges.tolist(),
                           "queries": [int((group == g).sum()) for g in range(bins)], "recall_at_1": {}}
    for res in results:
        ok = {r["query"]: r["correct"] for r in res.top1 if r["has_match"]}
        out["recall_at_1"][res.name] = [float(np.mean([ok[q] for q in queries[group == g]]))
                                        if (group == g).any() else float("nan") for g in range(bins)]
    return out


def format_table(results: list[MethodResult], title: str = "") -> str:
    """A plain-text table of the headline numbers."""
    head = f"{'method':32s} {'R@1':>6s} {'R@1%':>6s} {'R@1%seq':>7s} {'AR@5':>6s} {'AR@10':>6s} " \
           f"{'F1max':>6s} {'yaw err':>8s} {'queries':>8s}"
    lines = [title, head, "-" * len(head)] if title else [head, "-" * len(head)]
    for r in results:
        yaw = f"{r.yaw_error_mean_deg:7.2f}d" if r.yaw_error_mean_deg is not None else f"{'-':>8s}"
        ar5 = r.ar[4] if len(r.ar) >= 5 else math.nan
        ar10 = r.ar[9] if len(r.ar) >= 10 else math.nan
        lines.append(f"{r.name:32s} {r.recall_at_1:6.3f} {r.recall_at_1pct:6.3f} "
                     f"{r.recall_at_1pct_sequence:7.3f} {ar5:6.3f} {ar10:6.3f} "
                     f"{r.f1_max:6.3f} {yaw} {r.queries_with_match:8d}")
    return "\n".join(lines)


def write_results(results: list[MethodResult], out_dir: Path, config: EvalConfig, extra: dict[str, Any],
                  seq: CachedSequence, title: str) -> dict[str, Path]:
    """Table (txt + json), per-method curves (json) and the PNG plots."""
    from model import plots

    out_dir.mkdir(parents=True, exist_ok=True)
    table = format_table(results, title)
    paths = {"table_txt": out_dir / "results.txt", "table_json": out_dir / "results.json",
             "curves_json": out_dir / "curves.json"}
    paths["table_txt"].write_text(table + "\n")
    paths["table_json"].write_text(json.dumps({"config": asdict(config), **extra,
                                               "methods": [r.summary() for r in results]}, indent=2))
    paths["curves_json"].write_text(json.dumps({r.name: {"precision": r.pr_precision, "recall": r.pr_recall,
                                                         "ar": r.ar} for r in results}))
    paths["pr_png"] = plots.pr_curves(results, out_dir / "pr_curves.png", title)
    paths["recall_png"] = plots.recall_curves(results, out_dir / "recall_at_n.png", title)
    # the method with the best Recall@1 (the first on ties): the one whose remaining mistakes are worth a look
    shown = max(results, key=lambda r: -1.0 if np.isnan(r.recall_at_1) else r.recall_at_1)
    paths["trajectory_png"] = plots.trajectory(seq.poses, shown, out_dir / "trajectory.png",
                                               f"{title} - {shown.name} top-1")
    sweep = extra.get("movables")
    if sweep:
        centres = [0.5 * (a + b) for a, b in zip(sweep["edges_movable_share"][:-1],
                                                  sweep["edges_movable_share"][1:], strict=True)]
        paths["movables_png"] = plots.bar_sweep(centres, sweep["recall_at_1"],
                                                out_dir / "recall_vs_movables.png",
                                                "share of the query's points on movable objects",
                                                title=f"Recall@1 vs movable objects {title}".strip())
    return paths


def method_row(table: dict[str, Any], method: str, source: object = "results.json") -> dict[str, Any]:
    """The named method's row of a parsed ``results.json`` (``write_results``); KeyError if it is absent."""
    rows = {m["name"]: m for m in table["methods"]}
    if method not in rows:
        raise KeyError(f"{source}: no method {method!r} (it has {', '.join(map(repr, rows))})")
    return rows[method]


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


def rerank_rows(ring_key: bool, lateral_offsets_m: tuple[float, ...], lateral_penalty: float,
                ring_key_candidates: int, descriptor_weight: float, bev_weight: float,
                place_separation_m: float, candidate_separation_m: float = 0.0,
                ring_key_separation_m: float = 0.0, nearest_tolerance_m: float = 0.0,
                nearest_heading_tolerance_deg: float | None = None,
                verify_weight: float = 0.0) -> list[dict[str, Any]]:
    """``RerankScorer`` keyword sets of ``build_scorers``' re-ranking rows: the alignment alone, then one row
    per option that is on, each adding it to the row before (in this order)."""
    steps = [(ring_key, {"ring_key": True}),
             (tuple(lateral_offsets_m) != (0.0,), {"lateral_offsets_m": tuple(lateral_offsets_m),
                                                  "lateral_penalty": lateral_penalty}),
             (ring_key_candidates > 0, {"ring_key_candidates": ring_key_candidates}),
             (descriptor_weight > 0, {"descriptor_weight": descriptor_weight}),
             (bev_weight > 0, {"bev_weight": bev_weight}),
             (place_separation_m > 0, {"place_separation_m": place_separation_m}),
             (candidate_separation_m > 0, {"candidate_separation_m": candidate_separation_m}),
             (ring_key_separation_m > 0, {"ring_key_separation_m": ring_key_separation_m}),
             (nearest_tolerance_m > 0, {"nearest_tolerance_m": nearest_tolerance_m,
                                        "nearest_heading_tolerance_deg": nearest_heading_tolerance_deg}),
             (verify_weight > 0, {"verify_weight": verify_weight})]
    rows: list[dict[str, Any]] = [{}]
    for on, options in steps:
        if on:
            rows.append({**rows[-1], **options})
    return rows


def build_scorers(seq: CachedSequence, config: EvalConfig, checkpoints: list[tuple[str, Path]],
                  baselines: list[str], device: str = "cpu", progress: bool = True,
                  backend: str = "torch", rerank: int = 0, ring_key: bool = False,
                  lateral_offsets_m: tuple[float, ...] = (0.0,), lateral_penalty: float = 0.0,
                  ring_key_candidates: int = 0, descriptor_weight: float = 0.0,
                  bev_weight: float = 0.0, place_separation_m: float = 0.0,
                  candidate_separation_m: float = 0.0, ring_key_separation_m: float = 0.0,
                  nearest_tolerance_m: float = 0.0,
                  nearest_heading_tolerance_deg: float | None = None,
                  verify_weight: float = 0.0) -> list[Any]:
    """Scorers for the named checkpoints (label, path) and baselines (``BASELINES``).

    ``rerank > 0`` adds, after each checkpoint, the same network with its best ``rerank`` candidates
    re-ordered by range-image alignment (``RerankScorer``, model/rerank.py); ``ring_key`` adds one more
    row per checkpoint whose alignment score is fused with the ring-key distance (``rerank.fused_score``).
    ``lateral_offsets_m`` other than (0,) adds one more: the last row again with the query also aligned as
    seen from those sideways offsets (``rerank.align_lateral``, less ``lateral_penalty`` per metre).
    ``ring_key_candidates`` > 0 adds one more: the last row again with that many frames nearest by ring key
    re-ranked beside the descriptor's candidates. ``descriptor_weight`` > 0 adds one more: the last row again
    with that weight times the descriptor similarity added to the fused score (``rerank.with_descriptor``).
    ``bev_weight`` > 0 adds one more: the last row again with that weight times the bird's-eye-view
    registration score added (``rerank.with_bev``, model/bev.py). ``place_separation_m`` > 0 adds one more:
    the last row again with candidates within that distance of a better one moved after the others
    (``rerank.distinct_places``; ``separated_scores``). ``candidate_separation_m`` > 0 adds one more: the
    last row again with the descriptor's candidates chosen as distinct places
    (``RerankScorer(candidate_separation_m=)``). ``ring_key_separation_m`` > 0 adds one more: the last row
    again with the ring-key candidates chosen as distinct places (``RerankScorer(ring_key_separation_m=)``).

    "m2dp" and "map_closures" need optional packages (``pip install -e '.[baselines]'``); without them
    this raises ImportError naming the pip command before any other scorer is built.

    ``nearest_tolerance_m`` > 0 (needs ``bev_weight``) adds one more: the last row again with the top spot
    handed to the nearest agreeing candidate (``nearest_swapped``, the service's
    CCTNET_RERANK_NEAREST_TOLERANCE_M), with ``nearest_heading_tolerance_deg`` (None = placement only) the
    service's CCTNET_RERANK_NEAREST_HEADING_TOLERANCE_DEG. ``verify_weight`` > 0 (needs ``bev_weight``) adds
    one more: the last row again with that weight times the verified overlap added (``rerank.with_verified``,
    model/verify.py; not adopted by the service, docs/evaluation.md "Session 21").

    ``backend="onnx"`` encodes through ONNX Runtime (model/onnx_encoder.py), the service's fast path.
    """
    from model.checkpoint import load_model

    check_baselines(baselines)
    scorers: list[Any] = []
    for label, path in checkpoints:
        model = load_model(path, device=device)
        if model.spec.shape != seq.spec.shape:
            raise ValueError(f"{path}: model geometry {model.spec.shape} != data {seq.spec.shape}")
        if backend == "onnx":
            import torch

            from model.onnx_encoder import OnnxEncoder

            model = OnnxEncoder(model, threads=torch.get_num_threads())
        elif backend != "torch":
            raise ValueError(f"unknown backend {backend!r}; known: torch, onnx")
        scorers.append(NetworkScorer(model, seq, config, name=label, progress=progress))
        if rerank > 0:
            base = scorers[-1]
            scorers.extend(RerankScorer(base, rerank, **row) for row in rerank_rows(
                ring_key, lateral_offsets_m, lateral_penalty, ring_key_candidates, descriptor_weight,
                bev_weight, place_separation_m, candidate_separation_m, ring_key_separation_m,
                nearest_tolerance_m, nearest_heading_tolerance_deg, verify_weight))
    for name in baselines:
        if name == "scan_context":
            scorers.append(ScanContextScorer(seq, config, progress=progress))
        elif name == "fast_histogram":
            scorers.append(FastHistogramScorer(seq, config))
        elif name == "m2dp":
            scorers.append(M2DPScorer(seq, config, progress=progress))
        elif name.partition(":")[0] == "map_closures":
            window = name.partition(":")[2]
            scorers.append(MapClosuresScorer(seq, config, window=int(window) if window else None,
                                             progress=progress))
        else:
            raise ValueError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
    return scorers


def run_evaluation(seq: CachedSequence, config: EvalConfig, checkpoints: list[tuple[str, Path]],
                   baselines: list[str], out_dir: Path, cache_dir: Path | None, device: str = "cpu",
                   progress: bool = True, title: str | None = None,
                   backend: str = "torch", rerank: int = 0,
                   ring_key: bool = False, lateral_offsets_m: tuple[float, ...] = (0.0,),
                   lateral_penalty: float = 0.0, ring_key_candidates: int = 0,
                   descriptor_weight: float = 0.0, bev_weight: float = 0.0,
                   place_separation_m: float = 0.0, candidate_separation_m: float = 0.0,
                   ring_key_separation_m: float = 0.0,
                   nearest_tolerance_m: float = 0.0,
                   nearest_heading_tolerance_deg: float | None = None,
                   verify_weight: float = 0.0) -> tuple[list[MethodResult], dict]:
    """Ground truth, every method, the table and the plots for one sequence."""
    gt = ground_truth(seq, config, cache_dir, device=device, progress=progress)
    scorers = build_scorers(seq, config, checkpoints, baselines, device=device, progress=progress,
                            backend=backend, rerank=rerank, ring_key=ring_key,
                            lateral_offsets_m=lateral_offsets_m, lateral_penalty=lateral_penalty,
                            ring_key_candidates=ring_key_candidates, descriptor_weight=descriptor_weight,
                            bev_weight=bev_weight, place_separation_m=place_separation_m,
                            candidate_separation_m=candidate_separation_m,
                            ring_key_separation_m=ring_key_separation_m,
                            nearest_tolerance_m=nearest_tolerance_m,
                            nearest_heading_tolerance_deg=nearest_heading_tolerance_deg,
                            verify_weight=verify_weight)
    results = [evaluate_scorer(s, seq, gt, config) for s in scorers]
    extra = {"sequence": seq.name, "frames": len(seq), "ground_truth_seconds": gt.seconds,
             "ground_truth_pairs": gt.pairs_computed,
             "ground_truth_pairs_cached": len(getattr(gt, "memo", {})),
             "seconds_per_1000_pairs": gt.seconds / gt.pairs_computed * 1000 if gt.pairs_computed else None,
             "movables": movable_breakdown(results, seq)}
    paths = write_results(results, out_dir, config, extra, seq, title or seq.name)
    return results, {k: str(v) for k, v in paths.items()} | extra
