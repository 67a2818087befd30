"""Search: the k best keyframes of a map for an embedded query (``search``), and the ring keys it uses.

The index gives the descriptor's candidates, the ring key adds its own, and re-ranking aligns the query's
range image with each of theirs (model/rerank.py, ``search``). The other verbs of the service live in one
module per resource: service/maps.py, service/keyframes.py, service/embedding.py, service/indexing.py,
service/reembed.py.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
from starlette.concurrency import run_in_threadpool

from model.bev import BevConfig, BevMatch
from model.range_image import LidarSpec
from model.rerank import (
    CANDIDATE_POOL_FACTOR,
    align_lateral,
    combined_yaw,
    distinct_places,
    fused_score,
    nearest_agreeing,
    penalised,
    rerank_order,
    with_bev,
    with_descriptor,
)
from service import codec
from service.clock import Clock
from service.embedding import Embedded
from service.errors import ApiError
from service.index import MapIndex
from service.maps import get_index, image_spec, spec_of
from service.schemas import Hit, PoseOut, QueryFilters, Ranking
from service.state import ServiceState
from service.store.base import KeyframeRecord, MapRecord

T = TypeVar("T")

RING_KEY_CHUNK = 256  # stored range images decoded at a time when ring keys are filled in


# -------------------------------------------------------------------------------------------- ring keys
def with_ring_keys(state: ServiceState, record: MapRecord,
                   frames: list[KeyframeRecord]) -> list[KeyframeRecord]:
    """``frames`` with the ring key of every stored range image; keys missing from the store (keyframes
    imported from a snapshot, or written before keys were kept) are computed from the images and stored."""
    missing = [kf.id for kf in frames if kf.ring_key is None and kf.has_range_image]
    if not missing:
        return frames
    spec = image_spec(state, spec_of(record))
    keys: dict[int, np.ndarray] = {}
    for start in range(0, len(missing), RING_KEY_CHUNK):
        blobs = state.store.get_range_images(missing[start:start + RING_KEY_CHUNK])
        ids = [kid for kid, blob in blobs.items() if blob is not None]
        if ids:
            images = np.stack([codec.decode_range_image(blobs[kid]) for kid in ids])
            keys.update(zip(ids, ring_keys_of(images, spec), strict=True))
    state.store.set_ring_keys(keys)
    return [replace(kf, ring_key=keys[kf.id]) if kf.id in keys else kf for kf in frames]


def ring_keys_of(images: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """Scan Context ring keys ``[N, rings]`` (float32) of range images ``[N, H, W]``."""
    from model.baselines.scan_context import ScanContext

    return ScanContext(spec).ring_keys(images).astype(np.float32)


def candidate_ring_keys(index: MapIndex, ids: list[int], images: list[np.ndarray],
                        spec: LidarSpec) -> np.ndarray:
    """Ring keys ``[len(ids), rings]`` of the keyframes ``ids`` (range images ``images``): the index's, and
    for a keyframe it holds none of, computed from the image."""
    keys = index.ring_keys_of(ids)
    if keys is None:
        return ring_keys_of(np.stack(images), spec)
    missing = np.nonzero(np.isnan(keys).any(axis=1))[0]
    if len(missing):
        keys[missing] = ring_keys_of(np.stack([images[i] for i in missing]), spec)
    return keys


# ------------------------------------------------------------------------------------------------- search
async def hit_features(state: ServiceState, ids: list[int]) -> dict[int, np.ndarray]:
    """Column features of the hits: stored ones decoded, the others recomputed from the range images."""
    def stored() -> tuple[dict[int, bytes], dict[int, np.ndarray]]:
        blobs = state.store.get_column_features(ids)
        return blobs, {kid: codec.decode_features(b) for kid, b in blobs.items() if b}

    blobs, out = await run_in_threadpool(stored)
    missing = [kid for kid in ids if kid in blobs and not blobs[kid]]
    if missing:
        images = await run_in_threadpool(state.store.get_range_images, missing)
        have = [kid for kid in missing if images.get(kid) is not None]
        results = await state.encoder.encode_many([codec.decode_range_image(images[k]) for k in have])
        out.update({kid: feat for kid, (_, feat) in zip(have, results, strict=True)})
    return out


@dataclass
class SearchResult:
    hits: list[Hit]
    ranking: Ranking


@dataclass
class Aligned:
    keyframe_id: int
    yaw_deg: float
    score: float
    bev_score: float | None = None  # model/bev.py, when rerank_bev_weight > 0
    bev_offset_m: tuple[float, float] | None = None  # the query's x, y in the keyframe's frame, by BEV
    bev_yaw_deg: float | None = None  # BEV's own relative yaw (BevMatch.relative_yaw_deg)


def range_alignment(state: ServiceState, index: MapIndex, spec: LidarSpec, query_image: np.ndarray,
                    ids: list[int], similarity: dict[int, float],
                    query_key: np.ndarray | None = None) -> list[Aligned] | None:
    """The candidates ``ids`` (descriptor order) aligned with the query's range image, best first (ties keep
    the descriptor's order); None when one of them has no stored range image of the query's shape.
    Candidates deleted since the search are left out. One store read, then numpy: run it in a thread.

    "Best" is the alignment peak over the query's lateral views (``model.rerank.align_lateral`` with
    ``rerank_lateral_offsets_m``, less ``rerank_lateral_penalty_per_m`` per metre of the chosen view's
    offset), minus the scaled ring-key distance when ``rerank_ring_key_weight`` > 0
    (``model.rerank.fused_score``; the candidates' keys are the ones the map's index holds, and one that it
    lacks is computed from the candidate's image), plus
    ``rerank_descriptor_weight`` times the candidate's descriptor ``similarity`` (Eq. 11;
    ``model.rerank.with_descriptor``), plus ``rerank_bev_weight`` times the bird's-eye-view registration score
    of query and candidate (``model.bev.register`` on grids built from the same images, or held from an
    earlier query in the map's ``bev_grids`` cache; ``model.rerank.with_bev``). Each result's ``score`` is
    the alignment peak of the chosen view (the hit's ``yaw_score``); its yaw is that view's, or BEV's where
    the two differ by more than ``rerank_bev_yaw_switch_deg`` (``model.rerank.combined_yaw``; only when the
    BEV term is on).
    ``query_key`` is the query's ring key when the caller has it already."""
    blobs = state.store.get_range_images(ids)
    present = [kid for kid in ids if kid in blobs]
    if any(blobs[kid] is None for kid in present):
        return None
    if not present:
        return []
    images = [codec.decode_range_image(blobs[kid]) for kid in present]
    if any(img.shape != query_image.shape for img in images):
        return None
    settings = state.settings
    penalty = settings.rerank_lateral_penalty_per_m
    yaws, scores, offsets = align_lateral(query_image, np.stack(images), spec,
                                          settings.rerank_lateral_offsets_m, penalty)
    order_by = penalised(scores, offsets, penalty)
    weight = settings.rerank_ring_key_weight
    if weight > 0:
        from service.ring_keys import query_ring_key

        if query_key is None:
            query_key = query_ring_key(query_image, spec)
        keys = candidate_ring_keys(index, present, images, spec)
        distance = np.linalg.norm(keys - query_key, axis=1)
        order_by = fused_score(order_by, distance, weight=weight)
    if settings.rerank_descriptor_weight > 0:
        order_by = with_descriptor(order_by, np.array([similarity[kid] for kid in present]),
                                   settings.rerank_descriptor_weight)
    match: BevMatch | None = None
    if settings.rerank_bev_weight > 0:
        match = bev_match(index, present, query_image, images, spec, settings.bev_config())
        order_by = with_bev(order_by, match.score, settings.rerank_bev_weight)
        yaws = combined_yaw(yaws, match.relative_yaw_deg, settings.rerank_bev_yaw_switch_deg)
    if match is None:
        return [Aligned(present[i], float(yaws[i]), float(scores[i])) for i in rerank_order(order_by)]
    bev_yaws = match.relative_yaw_deg
    return [Aligned(present[i], float(yaws[i]), float(scores[i]), float(match.score[i]),
                    (float(match.shift_m[i, 0]), float(match.shift_m[i, 1])), float(bev_yaws[i]))
            for i in rerank_order(order_by)]


def bev_match(index: MapIndex, ids: list[int], query_image: np.ndarray, images: list[np.ndarray],
              spec: LidarSpec, config: BevConfig | None = None) -> BevMatch:
    """BEV registration (model/bev.py: score in [0, 1], yaw, shift) of the query against each candidate
    (keyframe ``ids[i]`` with range image ``images[i]``); candidates' grids come from the map's
    ``bev_grids`` cache where it holds them, and the ones built here go into it. ``config``: the grids'
    geometry (model.bev's defaults if None), whose side must be the cache's."""
    from model.bev import BevConfig, occupancy, raised_points, register

    config = config or BevConfig()
    if config.cells != index.bev_grids.cells:
        raise ValueError(f"BEV grids of side {config.cells} asked of a cache of side {index.bev_grids.cells}")
    held = index.bev_grids.get_many(ids)
    built = {kid: occupancy(raised_points(image, spec, config.raised_m), config)
             for kid, image in zip(ids, images, strict=True) if kid not in held}
    index.bev_grids.put_many(built)
    grids = np.stack([held[kid] if kid in held else built[kid] for kid in ids])
    return register(raised_points(query_image, spec, config.raised_m), grids, config)


async def search(state: ServiceState, record: MapRecord, query: Embedded, k: int, filters: QueryFilters,
                 session_id: str | None, timestamp: float | None, clock: Clock,
                 rerank: bool = True, min_separation_m: float | None = None) -> SearchResult:
    """The k best keyframes for the query after the filters (and ``min_similarity``), best first.

    Re-ranking (ranking ``range_alignment``): the index gives the descriptor's best ``max(k,
    settings.rerank_candidates)`` candidates (with ``settings.rerank_candidate_separation_m`` > 0, the first
    that many of ``model.rerank.distinct_places`` over its best ``CANDIDATE_POOL_FACTOR`` times as many: one
    frame per place where the descriptor's top is crowded with near-copies) and the ring key's
    ``settings.rerank_ring_key_candidates`` (``ring_key_candidates``: one per place with
    ``settings.rerank_ring_key_separation_m`` > 0), the query's range image is
    aligned with each of theirs (``model.rerank.align_lateral``, one store read; ordered with the ring-key and
    descriptor terms unless their weights are 0, see ``range_alignment``), and the k best are returned; each
    hit's yaw and yaw_score come from that alignment, its similarity is still the descriptor's Eq. 11 value.
    The time of that stage goes to the clock's ``rerank`` stage.

    Descriptor order (ranking ``descriptor``, column-feature yaw, as before re-ranking existed) when:
      * re-ranking is off: ``settings.rerank_candidates`` is 0 (``CCTNET_RERANK_CANDIDATES=0``) or the
        request said ``rerank: false``;
      * the map was created with ``keep_range_images: false``;
      * some candidate has no stored range image (or one of another shape than the query's): then the
        descriptor's first k candidates are returned.

    Distinct places (``min_separation_m`` > 0; None = ``settings.min_separation_m``): the ranked candidates
    (the re-ranked ones, or the descriptor's best ``max(k, settings.rerank_candidates)``) are reordered by
    ``model.rerank.distinct_places`` over their indexed positions before the k best are taken.

    Keyframes deleted between the search and the store reads are dropped, so fewer than k hits can come
    back.
    """
    from model.yaw import estimate_yaw_batch

    index = get_index(state, record)
    prior = filters.pose_prior.to_matrix()[:3, 3] if filters.pose_prior is not None else None

    # A callable, run under the lock of each index call that needs it: keyframes can be added between the
    # descriptor search and the ring-key search, so each builds the mask for the rows the index then has.
    def excluded() -> np.ndarray:
        return index.excluded_positions(session_id, timestamp, filters.exclude_session_within_s,
                                        filters.exclude_session_last_n, filters.exclude_ids, prior,
                                        filters.radius_m)

    separation = state.settings.min_separation_m if min_separation_m is None else min_separation_m
    candidates = state.settings.rerank_candidates if rerank and record.keep_range_images else 0
    pool = candidates or (state.settings.rerank_candidates if separation > 0 else 0)
    candidate_separation = state.settings.rerank_candidate_separation_m if candidates else 0.0
    fetch = max(k, pool * CANDIDATE_POOL_FACTOR if candidate_separation > 0 else pool)
    ranked = await run_in_threadpool(index.search, query.descriptor, fetch, excluded, filters.min_similarity)
    if candidate_separation > 0:  # the descriptor's candidates as distinct places
        ranked = distinct_first(index, ranked, [kid for kid, _ in ranked], candidate_separation)
        ranked = ranked[:max(k, pool)]
    query_key = None  # the query's ring key, computed once for the ring-key candidates and the fusion
    if candidates and state.settings.rerank_ring_key_candidates > 0:
        from service.ring_keys import query_ring_key

        skip = {kid for kid, _ in ranked}
        query_key = await run_in_threadpool(query_ring_key, query.image, image_spec(state, spec_of(record)))
        ranked += await run_in_threadpool(
            ring_key_candidates, index, query_key, query.descriptor,
            state.settings.rerank_ring_key_candidates, state.settings.rerank_ring_key_separation_m, skip,
            excluded, filters.min_similarity)
    similarity = dict(ranked)

    async def records(ids: list[int]) -> dict[int, KeyframeRecord]:
        # keyframes deleted between the search and this lookup are missing from the answer, and dropped
        return await run_in_threadpool(state.store.get_keyframes, record.id, ids)

    def hit(kf: KeyframeRecord, yaw: float, score: float, bev_score: float | None = None,
            bev_offset_m: tuple[float, float] | None = None) -> Hit:
        sim = similarity[kf.id]
        return Hit(keyframe_id=kf.id, similarity=sim, overlap_estimate=float(np.clip(sim, 0.0, 1.0)),
                   yaw_deg=yaw, yaw_score=score, bev_score=bev_score,
                   bev_offset_m=None if bev_offset_m is None else list(bev_offset_m),
                   pose=PoseOut.from_matrix(kf.pose),
                   timestamp=kf.timestamp, robot_id=kf.robot_id, session_id=kf.session_id, tags=kf.tags,
                   metadata=kf.metadata)

    if candidates:
        clock.lap("search")
        aligned = await run_in_threadpool(range_alignment, state, index, image_spec(state, spec_of(record)),
                                          query.image,
                                          [kid for kid, _ in ranked], similarity, query_key)
        clock.lap("rerank")
        if aligned is not None:
            best = distinct_first(index, aligned, [a.keyframe_id for a in aligned], separation)
            best = nearest_first(index, best, state.settings.rerank_nearest_tolerance_m,
                                 state.settings.rerank_nearest_heading_tolerance_deg)[:k]
            frames = await records([a.keyframe_id for a in best])
            return SearchResult([hit(frames[a.keyframe_id], a.yaw_deg, a.score, a.bev_score, a.bev_offset_m)
                                 for a in best if a.keyframe_id in frames], "range_alignment")

    frames = await records([kid for kid, _ in ranked])
    found = [kid for kid, _ in ranked if kid in frames]
    ids = distinct_first(index, found, found, separation)[:k]
    features = await hit_features(state, ids)
    present = [kid for kid in ids if kid in features]
    if not present:
        return SearchResult([], "descriptor")
    yaws, scores = await run_in_threadpool(
        estimate_yaw_batch, query.features, np.stack([features[kid] for kid in present]))
    return SearchResult([hit(frames[kid], float(yaw), float(score))
                         for kid, yaw, score in zip(present, yaws, scores, strict=True)], "descriptor")


def ring_key_candidates(index: MapIndex, query_key: np.ndarray, query_descriptor: np.ndarray, count: int,
                        separation_m: float, skip: set[int], excluded: Callable[[], np.ndarray],
                        min_similarity: float) -> list[tuple[int, float]]:
    """The re-ranked candidates by ring key, (keyframe id, similarity), that are not in ``skip`` (the
    descriptor's).

    With ``separation_m`` 0 the ``count`` nearest by ring key outside ``skip``. Otherwise, as
    ``model.evaluate.RerankScorer`` does with ``ring_key_separation_m``: the first ``count`` of
    ``model.rerank.distinct_places`` over the ``CANDIDATE_POOL_FACTOR * count`` nearest (``skip`` included,
    so a place the descriptor already brought in still suppresses its near-copies), less those in ``skip``.
    """
    if separation_m <= 0:
        return index.ring_key_neighbours(query_key, query_descriptor, count, skip, excluded, min_similarity)
    pool = index.ring_key_neighbours(query_key, query_descriptor, count * CANDIDATE_POOL_FACTOR, set(),
                                     excluded, min_similarity)
    distinct = distinct_first(index, pool, [kid for kid, _ in pool], separation_m)[:count]
    return [item for item in distinct if item[0] not in skip]


def distinct_first(index: MapIndex, items: list[T], keyframe_ids: list[int], separation_m: float) -> list[T]:
    """``items`` (ranked best first, one per keyframe id) with distinct places first
    (``model.rerank.distinct_places`` over the keyframes' indexed positions); unchanged when the separation
    is 0."""
    if separation_m <= 0 or len(items) < 2:
        return items
    return [items[i] for i in distinct_places(index.positions_of(keyframe_ids), separation_m)]


def nearest_first(index: MapIndex, aligned: list[Aligned], tolerance_m: float,
                  heading_tolerance_deg: float | None = None) -> list[Aligned]:
    """``aligned`` (best first) with the top spot handed to ``model.rerank.nearest_agreeing``'s candidate:
    of those whose BEV registrations place the query within ``tolerance_m`` of where the best one's does
    (and, with ``heading_tolerance_deg``, turn it to within that many degrees of the best one's heading),
    the one whose keyframe stands nearest there; the two swap places. Unchanged when the tolerance is 0 or the
    BEV term was not computed. Why: the BEV term scores a street alike from every frame within its reach,
    so the best-scored frame is often metres farther from the query than another frame of the same street
    (docs/evaluation.md, "Session 16")."""
    from model.bev import placed_query_heading_deg, placed_query_xy

    if tolerance_m <= 0 or len(aligned) < 2 or any(a.bev_offset_m is None for a in aligned):
        return aligned
    poses = index.planar_poses_of([a.keyframe_id for a in aligned])
    placed = placed_query_xy(poses, np.array([a.bev_offset_m for a in aligned]))
    headings = None
    if heading_tolerance_deg is not None:
        headings = placed_query_heading_deg(poses, np.array([a.bev_yaw_deg for a in aligned], dtype=float))
    chosen = nearest_agreeing(0, poses[:, :2, 3], placed, tolerance_m, headings, heading_tolerance_deg)
    if chosen == 0:
        return aligned
    out = list(aligned)
    out[0], out[chosen] = out[chosen], out[0]
    return out


def check_k(state: ServiceState, k: int) -> None:
    if k > state.settings.max_k:
        raise ApiError(422, "k_too_large", f"k={k} exceeds the limit {state.settings.max_k}")
