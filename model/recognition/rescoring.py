"""Re-scoring the candidates: range-image alignment over lateral views, fused with the ring-key distance,
the descriptor similarity and the bird's-eye-view registration (model/rerank.py, model/bev.py), and
optionally the verified overlap under BEV's pose (model/verify.py).

A candidate's fused score depends on it and the query alone: alignment peak of the best lateral view less
its penalty, less ``ring_key_weight`` x the scaled ring-key distance, plus ``descriptor_weight`` x its
similarity, plus ``bev_weight`` x its BEV score. Its yaw is the alignment's, or BEV's where the two differ by
more than ``bev_yaw_switch_deg`` (``model.rerank.combined_yaw``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.bev import BevConfig, BevMatch
from model.range_image import LidarSpec
from model.recognition.candidates import query_ring_key, ring_keys_of
from model.recognition.config import RecognizerConfig
from model.recognition.interfaces import KeyframeSource, Match
from model.rerank import (
    COLUMN_POOL,
    ROW_POOL,
    align_lateral_pooled,
    combined_yaw,
    fused_score,
    penalised,
    rerank_order,
    with_bev,
    with_descriptor,
)


def bev_grid(image: np.ndarray, spec: LidarSpec, config: BevConfig) -> np.ndarray:
    """The 0/1 occupancy grid ``[cells, cells]`` of a range image's raised points (``model.bev``)."""
    from model.bev import occupancy, raised_points

    return occupancy(raised_points(image, spec, config.raised_m), config)


@dataclass
class Rescored:
    """The candidates best first, and the best fused score."""

    matches: list[Match]
    best_score: float


class Rescorer:
    """The second stage's score of each candidate, see the module docstring."""

    def __init__(self, config: RecognizerConfig) -> None:
        self.config = config
        self.bev = config.bev_config() if config.bev_weight > 0 else None

    def __call__(self, source: KeyframeSource, image: np.ndarray, spec: LidarSpec, ids: list[int],
                 similarity: dict[int, float], query_key: np.ndarray | None,
                 stages_ms: dict[str, float]) -> Rescored | None:
        """The candidates ``ids`` (descriptor order) re-scored, best first (ties keep that order); None when
        one of them has no stored range image of the query's shape. Deleted candidates are left out.

        The candidates' full range images are read only where a stage needs them (a BEV grid or ring key
        the source does not hold, the verified overlap): with the source's caches warm a query reads none.
        A candidate deleted between the alignment and such a read gives None too (a rare race)."""
        import time

        cfg = self.config
        start = time.perf_counter()
        inputs = source.alignment_inputs(ids, image.shape, ROW_POOL, COLUMN_POOL)
        present = [kid for kid in ids if kid in inputs]
        if any(inputs[kid] is None for kid in present):
            return None
        if not present:
            return Rescored([], float("nan"))
        images = _Images(source, image.shape)
        lap = Lap(stages_ms, start)
        lap("read")
        yaws, peaks, offsets = align_lateral_pooled(image, np.stack([inputs[kid] for kid in present]), spec,
                                                    cfg.lateral_offsets_m, cfg.lateral_penalty_per_m)
        score = penalised(peaks, offsets, cfg.lateral_penalty_per_m)
        lap("align")
        try:
            return self._fused(source, image, spec, present, similarity, query_key, images, yaws, peaks,
                               score, lap)
        except _Vanished:
            return None

    def _fused(self, source: KeyframeSource, image: np.ndarray, spec: LidarSpec, present: list[int],
               similarity: dict[int, float], query_key: np.ndarray | None, images: _Images, yaws: np.ndarray,
               peaks: np.ndarray, score: np.ndarray, lap: Lap) -> Rescored:
        cfg = self.config
        if cfg.ring_key_weight > 0:
            if query_key is None:
                query_key = query_ring_key(image, spec)
            keys = self._ring_keys(source, present, images, spec)
            score = fused_score(score, np.linalg.norm(keys - query_key, axis=1), weight=cfg.ring_key_weight)
        if cfg.descriptor_weight > 0:
            score = with_descriptor(score, np.array([similarity[kid] for kid in present]),
                                    cfg.descriptor_weight)
        lap("fuse")
        match: BevMatch | None = None
        registered = np.ones(len(present), dtype=bool)
        if self.bev is not None:
            match, registered = self._bev(source, image, spec, present, images, score, lap)
            score = with_bev(score, match.score, cfg.bev_weight)
            yaws = combined_yaw(yaws, match.relative_yaw_deg, cfg.bev_yaw_switch_deg)
            lap("bev_register")
            if cfg.verify_weight > 0:
                from model.rerank import with_verified
                from model.verify import verified_overlaps

                verified = verified_overlaps(image, np.stack(images(present)), match, spec)
                score = with_verified(score, verified, cfg.verify_weight)
                lap("verify")
        order = rerank_order(score)
        if match is None:
            matches = [Match(present[i], similarity[present[i]], float(score[i]), float(yaws[i]),
                             float(peaks[i])) for i in order]
        else:
            bev_yaws = match.relative_yaw_deg
            matches = [Match(present[i], similarity[present[i]], float(score[i]), float(yaws[i]),
                             float(peaks[i]), float(match.score[i]),
                             _offset(match.shift_m[i]) if registered[i] else None,
                             float(bev_yaws[i]) if registered[i] else None)
                       for i in order]
        return Rescored(matches, float(score[order[0]]))

    def _bev(self, source: KeyframeSource, image: np.ndarray, spec: LidarSpec, present: list[int],
             images: _Images, score: np.ndarray, lap: Lap) -> tuple[BevMatch, np.ndarray]:
        """BEV registration of the best ``bev_candidates`` by ``score`` (all when 0): the match over every
        candidate, with score 0 and NaN yaw and shift where not registered, and which were."""
        from model.bev import raised_points, register

        assert self.bev is not None
        limit = self.config.bev_candidates
        chosen = np.arange(len(present))
        if 0 < limit < len(present):
            chosen = np.sort(rerank_order(score)[:limit])
        grids = source.bev_grids([present[i] for i in chosen], images, spec, self.bev)
        lap("bev_grids")
        found = register(raised_points(image, spec, self.bev.raised_m), grids, self.bev)
        registered = np.zeros(len(present), dtype=bool)
        registered[chosen] = True
        if len(chosen) == len(present):
            return found, registered
        n = len(present)
        bev_score, yaw, shift = np.zeros(n), np.full(n, np.nan), np.full((n, 2), np.nan)
        bev_score[chosen], yaw[chosen], shift[chosen] = found.score, found.yaw_deg, found.shift_m
        return BevMatch(bev_score, yaw, shift), registered

    @staticmethod
    def _ring_keys(source: KeyframeSource, ids: list[int], images: _Images, spec: LidarSpec) -> np.ndarray:
        """The source's ring keys of the candidates; one it lacks is computed from the image."""
        keys = source.ring_keys(ids)
        if keys is None:
            return ring_keys_of(np.stack(images(ids)), spec)
        missing = np.nonzero(np.isnan(keys).any(axis=1))[0]
        if len(missing):
            keys[missing] = ring_keys_of(np.stack(images([ids[i] for i in missing])), spec)
        return keys


def _offset(shift_m: np.ndarray) -> tuple[float, float]:
    return float(shift_m[0]), float(shift_m[1])


class _Vanished(Exception):
    """A candidate's range image is gone (deleted meanwhile) or is not of the query's shape."""


class _Images:
    """The candidates' full range images, read from the source on demand and kept for the query."""

    def __init__(self, source: KeyframeSource, shape: tuple[int, ...]) -> None:
        self.source = source
        self.shape = tuple(shape)
        self._read: dict[int, np.ndarray] = {}

    def __call__(self, ids: list[int]) -> list[np.ndarray]:
        """The range images of ``ids``; raises ``_Vanished`` when one is missing or of another shape."""
        wanted = [kid for kid in ids if kid not in self._read]
        if wanted:
            for kid, img in self.source.range_images(wanted).items():
                if img is not None and img.shape == self.shape:
                    self._read[kid] = img
        if any(kid not in self._read for kid in ids):
            raise _Vanished
        return [self._read[kid] for kid in ids]


class Lap:
    """Adds the time since the last lap to ``stages_ms[stage]``."""

    def __init__(self, stages_ms: dict[str, float], start: float) -> None:
        self.stages_ms = stages_ms
        self.last = start

    def __call__(self, stage: str) -> None:
        import time

        now = time.perf_counter()
        self.stages_ms[stage] = self.stages_ms.get(stage, 0.0) + (now - self.last) * 1000.0
        self.last = now
