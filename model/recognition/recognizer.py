"""The recogniser: one object that answers a place query against a map, stage by stage.

    candidates (descriptor top-N, ring key; the index applies the filters and pose prior)
      -> re-scoring (range-image alignment with lateral views, ring key, descriptor, BEV registration)
      -> distinct places (min separation) -> nearest-frame placement -> the k best
      -> verification of the best ``verify_top`` (registration: relative pose, verified overlap, accepted)

or, with re-scoring off (profile ``fast``, a request's ``rerank: false``, a map without range images, or a
candidate lacking one), the descriptor's order as distinct places with the column-feature yaw. The service
(service/search.py) and ``cctnet eval`` (model/evaluation) drive this same class, each through its own
``DescriptorIndex`` and ``KeyframeSource``, so what is evaluated is what is served.
"""

from __future__ import annotations

import time

import numpy as np

from model.recognition.candidates import DescriptorCandidates, RingKeyCandidates, query_ring_key
from model.recognition.config import RecognizerConfig
from model.recognition.interfaces import DescriptorIndex, KeyframeSource, Match, Query, Recognition
from model.recognition.places import NearestPlacement, distinct_first
from model.recognition.rescoring import Lap, Rescorer
from model.recognition.verification import Verifier

RANGE_ALIGNMENT = "range_alignment"
DESCRIPTOR = "descriptor"


class Recognizer:
    """Composes the stages of one ``RecognizerConfig``. Stateless between queries (caches live behind the
    ``KeyframeSource``), so one instance serves concurrent queries."""

    def __init__(self, config: RecognizerConfig | None = None) -> None:
        self.config = config = config or RecognizerConfig()
        self.descriptor_candidates = DescriptorCandidates(config.candidate_separation_m)
        self.ring_key_candidates = RingKeyCandidates(config.ring_key_candidates, config.ring_key_separation_m)
        self.rescorer = Rescorer(config)
        self.placement = NearestPlacement(config.nearest_tolerance_m, config.nearest_heading_tolerance_deg)
        self.verifier = Verifier(config)

    def recognize(self, query: Query, k: int, index: DescriptorIndex, source: KeyframeSource, *,
                  rerank: bool = True, min_separation_m: float | None = None,
                  yaw: bool = True, verify: bool = True) -> Recognition:
        """The ``k`` best keyframes for ``query``, best first.

        Args:
            rerank: False keeps the descriptor's order (as the profile ``fast``).
            min_separation_m: the distinct places' radius; None = the config's.
            yaw: False skips the column-feature yaw of descriptor-ordered hits (their yaw is then NaN).
            verify: False leaves every hit unverified (as ``verify_top=0``).
        """
        found = self._recognize(query, k, index, source, rerank=rerank, min_separation_m=min_separation_m,
                                yaw=yaw)
        if verify and self.config.verify_top > 0:
            found.matches = self.verifier(query.image, query.spec, found.matches, source, found.stages_ms)
        return found

    def _recognize(self, query: Query, k: int, index: DescriptorIndex, source: KeyframeSource, *,
                   rerank: bool, min_separation_m: float | None, yaw: bool) -> Recognition:
        cfg = self.config
        stages: dict[str, float] = {}
        lap = Lap(stages, time.perf_counter())
        separation = cfg.min_separation_m if min_separation_m is None else min_separation_m
        count = cfg.candidates if rerank and cfg.reranks else 0
        ranked, query_key = self.candidates(query, k, index, source, rerank=bool(count),
                                            pool=count or (cfg.candidates if separation > 0 else 0))
        lap("candidates")
        similarity = dict(ranked)
        if count:
            rescored = self.rescorer(source, query.image, query.spec, [kid for kid, _ in ranked], similarity,
                                     query_key, stages)
            lap.last = time.perf_counter()
            if rescored is not None:
                best = self.placed(source, rescored.matches, separation, k)
                lap("places")
                return Recognition(best, RANGE_ALIGNMENT, rescored.best_score, stages)
        ids = distinct_first(source, [kid for kid, _ in ranked], [kid for kid, _ in ranked], separation)[:k]
        lap("places")
        confidence = similarity[ids[0]] if ids else float("nan")
        if not yaw:
            return Recognition([Match(kid, similarity[kid], similarity[kid], float("nan"), float("nan"))
                                for kid in ids], DESCRIPTOR, confidence, stages)
        matches = self.descriptor_yaw(query, ids, similarity, source)
        lap("features")
        return Recognition(matches, DESCRIPTOR, confidence, stages)

    def candidates(self, query: Query, k: int, index: DescriptorIndex, source: KeyframeSource, *,
                   rerank: bool = True, pool: int | None = None) -> tuple[list[tuple[int, float]],
                                                                          np.ndarray | None]:
        """The (keyframe id, similarity) candidates of a query, and its ring key where the ring-key
        candidates needed it. ``rerank``: the descriptor's ``candidates`` as distinct places plus the ring
        key's, for re-scoring; else the descriptor's best ``pool`` (default: ``candidates``) as they are."""
        cfg = self.config
        if not rerank:
            pool = cfg.candidates if pool is None else pool
            return DescriptorCandidates(0.0)(index, source, query.descriptor, k, pool), None
        ranked = self.descriptor_candidates(index, source, query.descriptor, k, cfg.candidates)
        if self.ring_key_candidates.count <= 0:
            return ranked, None
        query_key = query_ring_key(query.image, query.spec)
        return ranked + self.ring_key_candidates(index, source, query_key, query.descriptor,
                                                 {kid for kid, _ in ranked}), query_key

    def placed(self, source: KeyframeSource, rescored: list[Match], separation_m: float,
               k: int) -> list[Match]:
        """Re-scored hits (best score first) in the answer's order: distinct places of ``separation_m``
        first, the nearest agreeing frame on top (``NearestPlacement``), the ``k`` best."""
        best = distinct_first(source, rescored, [m.keyframe_id for m in rescored], separation_m)
        return self.placement(source, best)[:k]

    @staticmethod
    def descriptor_yaw(query: Query, ids: list[int], similarity: dict[int, float],
                       source: KeyframeSource) -> list[Match]:
        """Descriptor-ordered hits with the yaw of the column features' cross-correlation
        (``model.yaw.estimate_yaw_batch``); a keyframe without features (deleted meanwhile) is dropped."""
        from model.yaw import estimate_yaw_batch

        if query.features is None:
            raise ValueError("the descriptor order's yaw needs the query's column features")
        features = source.column_features(ids)
        present = [kid for kid in ids if kid in features]
        if not present:
            return []
        yaws, scores = estimate_yaw_batch(query.features, np.stack([features[kid] for kid in present]))
        return [Match(kid, similarity[kid], similarity[kid], float(y), float(s))
                for kid, y, s in zip(present, yaws, scores, strict=True)]
