"""Candidate generation: the descriptor's best keyframes and the nearest by ring key, as distinct places.

The pose prior (a radius around a given position) is one of the filters the ``DescriptorIndex`` applies.
"""

from __future__ import annotations

import numpy as np

from model.recognition.interfaces import DescriptorIndex, KeyframeSource
from model.recognition.places import distinct_first
from model.rerank import CANDIDATE_POOL_FACTOR


def query_ring_key(image: np.ndarray, spec) -> np.ndarray:  # noqa: ANN001 - LidarSpec
    """The Scan Context ring key of one range image ``[H, W]`` (float64, as Scan Context computes it; the
    keyframes' keys are held as float32)."""
    from model.baselines.scan_context import ScanContext

    return ScanContext(spec).ring_keys(image[None])[0]


def ring_keys_of(images: np.ndarray, spec) -> np.ndarray:  # noqa: ANN001 - LidarSpec
    """Scan Context ring keys ``[N, rings]`` (float32) of range images ``[N, H, W]``."""
    from model.baselines.scan_context import ScanContext

    return ScanContext(spec).ring_keys(images).astype(np.float32)


class DescriptorCandidates:
    """The descriptor's best ``count`` keyframes; with ``separation_m`` > 0 the first ``count`` of
    ``model.rerank.distinct_places`` over its best ``CANDIDATE_POOL_FACTOR`` times as many (one frame per
    place where the top is crowded with near-copies)."""

    def __init__(self, separation_m: float) -> None:
        self.separation_m = separation_m

    def __call__(self, index: DescriptorIndex, source: KeyframeSource, descriptor: np.ndarray, k: int,
                 count: int) -> list[tuple[int, float]]:
        fetch = max(k, count * CANDIDATE_POOL_FACTOR if self.separation_m > 0 else count)
        ranked = index.search(descriptor, fetch)
        if self.separation_m > 0:
            ranked = distinct_first(source, ranked, [kid for kid, _ in ranked], self.separation_m)
            ranked = ranked[:max(k, count)]
        return ranked


class RingKeyCandidates:
    """The ``count`` keyframes nearest to the query by ring key that the descriptor did not bring in
    (``skip``). With ``separation_m`` > 0: the first ``count`` of ``distinct_places`` over the
    ``CANDIDATE_POOL_FACTOR * count`` nearest (``skip`` included, so a place the descriptor already brought
    in still suppresses its near-copies), less those in ``skip``."""

    def __init__(self, count: int, separation_m: float) -> None:
        self.count = count
        self.separation_m = separation_m

    def __call__(self, index: DescriptorIndex, source: KeyframeSource, query_key: np.ndarray,
                 descriptor: np.ndarray, skip: set[int]) -> list[tuple[int, float]]:
        if self.count <= 0:
            return []
        if self.separation_m <= 0:
            return index.ring_key_neighbours(query_key, descriptor, self.count, skip)
        pool = index.ring_key_neighbours(query_key, descriptor, self.count * CANDIDATE_POOL_FACTOR, set())
        distinct = distinct_first(source, pool, [kid for kid, _ in pool], self.separation_m)[:self.count]
        return [item for item in distinct if item[0] not in skip]
