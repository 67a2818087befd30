"""The service's verbs, between the routers (HTTP) and the store / index / encoder.

Keyframes keep their column features (float16, zlib) so that the yaw of every hit comes from one
cross-correlation, with no extra forward pass; when the map keeps range images (the default) a map can
also be re-embedded with a new model, and queries re-rank the descriptor's best candidates by range-image
alignment (model/rerank.py, ``search``).
"""

from __future__ import annotations

import time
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
from service.app import ServiceState
from service.decode import RawScan, decode_scan, to_range_image
from service.errors import ApiError
from service.index import Entry, MapIndex
from service.schemas import (
    Hit,
    KeyframeCreate,
    KeyframePublic,
    LidarGeometry,
    MapPublic,
    MapStats,
    PoseOut,
    QueryFilters,
    Ranking,
    Timings,
)
from service.store.base import Embedding, KeyframeRecord, MapGone, MapRecord, NewKeyframe

T = TypeVar("T")

MS = 1000.0
REEMBED_CHUNK = 64
RING_KEY_CHUNK = 256  # stored range images decoded at a time when ring keys are filled in


@dataclass
class Embedded:
    image: np.ndarray
    descriptor: np.ndarray
    features: np.ndarray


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


# ------------------------------------------------------------------------------------------------- maps
def spec_of(record: MapRecord) -> LidarSpec:
    return LidarSpec.from_dict(record.geometry)


def needs_reembed(state: ServiceState, record: MapRecord) -> bool:
    return record.model_checksum != state.model.checksum


def get_map(state: ServiceState, name: str) -> MapRecord:
    record = state.store.get_map(name)
    if record is None:
        raise ApiError(404, "map_not_found", f"no map named {name!r}")
    return record


def get_index(state: ServiceState, record: MapRecord) -> MapIndex:
    index = state.indexes.get(record.id)
    if index is None:  # every map is indexed at start-up and creation: it was deleted under this request
        raise ApiError(404, "map_not_found", f"map {record.name!r} was deleted")
    return index


def require_current(state: ServiceState, record: MapRecord) -> None:
    if needs_reembed(state, record):
        raise ApiError(409, "map_needs_reembed",
                       f"map {record.name!r} was embedded by model {record.model_checksum[:12]}, the service "
                       f"runs {state.model.checksum[:12]}; POST /v1/maps/{record.name}/reembed first")


def entry_of(kf: KeyframeRecord) -> Entry:
    return Entry(kf.id, kf.descriptor, kf.pose[:3, 3].copy(), kf.timestamp, kf.session_id, kf.ring_key,
                 np.array(kf.pose[:2, :2], dtype=np.float64))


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


def index_map(state: ServiceState, record: MapRecord) -> None:
    """(Re)build one map's index from the store. Maps of another model stay empty until re-embedded."""
    index = state.indexes.create(record.id, record.index_kind)
    if not needs_reembed(state, record):
        frames = list(state.store.iter_keyframes(record.id))
        index.add(entry_of(kf) for kf in with_ring_keys(state, record, frames))
    state.metrics.keyframes.labels(record.name).set(state.store.map_stats(record.id)[0])


def index_new_map(state: ServiceState, record: MapRecord) -> None:
    """Index a map that this request has just created (create, import), or 404 ``map_not_found`` when an
    admin deleted it in the meantime, leaving no index and no metric of it behind.

    The delete can win as soon as the creating transaction commits: it drops the index and the metric after
    its store delete, and if that happens before this request creates them, they would outlive the map.
    Checking the store after indexing closes the gap: a delete whose store write came before the check is
    seen here and undone here; one that comes after it also drops what this request created.
    """
    index_map(state, record)
    current = state.store.get_map(record.name)
    if current is None or current.id != record.id:
        state.indexes.drop(record.id)
        state.metrics.keyframes.remove(record.name)
        raise ApiError(404, "map_not_found", f"map {record.name!r} was deleted while it was being created")


def map_public(state: ServiceState, record: MapRecord) -> MapPublic:
    count, size = state.store.map_stats(record.id)
    return MapPublic(name=record.name, geometry=LidarGeometry(**record.geometry),
                     index_kind=record.index_kind,
                     description=record.description, keep_range_images=record.keep_range_images,
                     store_column_features=record.store_column_features,
                     created_at=record.created_at, model_checksum=record.model_checksum,
                     needs_reembed=needs_reembed(state, record), stats=MapStats(keyframes=count, bytes=size))


def check_geometry(state: ServiceState, spec: LidarSpec) -> None:
    """Refuse a geometry that cannot be resampled onto the model's input: larger than
    ``MAX_SENSOR_PIXELS`` or seeing none of the model's rows. A geometry of another image size is
    resampled onto the model's rows and columns (``model.canonical``, see ``image_spec``)."""
    from model.canonical import MAX_SENSOR_PIXELS, shares_rows

    if spec.shape == state.model.spec.shape:
        return
    if spec.beams * spec.width > MAX_SENSOR_PIXELS:
        raise ApiError(422, "geometry_mismatch",
                       f"the sensor makes {spec.beams}x{spec.width} range images, more than the "
                       f"{MAX_SENSOR_PIXELS} pixels resampled onto the model's input")
    if not shares_rows(spec, state.model.spec):
        raise ApiError(422, "geometry_mismatch",
                       f"the sensor's field of view (+{spec.fov_up_deg} to -{spec.fov_down_deg} deg) misses "
                       f"every row of the model's input (+{state.model.spec.fov_up_deg} to "
                       f"-{state.model.spec.fov_down_deg} deg); pick a matching geometry")


def image_spec(state: ServiceState, spec: LidarSpec) -> LidarSpec:
    """Geometry of the range images kept and compared for a map of sensor ``spec``: its own when it makes
    the model's image size (projected as given), else the model's (resampled by ``model.canonical``)."""
    return spec if spec.shape == state.model.spec.shape else state.model.spec


def model_image(state: ServiceState, img: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """A sensor's range image as the model's input (unchanged when it has the model's size)."""
    if spec.shape == state.model.spec.shape:
        return img
    from model.canonical import resample_range_image

    return resample_range_image(img, spec, state.model.spec)


# ------------------------------------------------------------------------------------------------- embedding
def _decode_all(state: ServiceState, spec: LidarSpec, scans: list[RawScan]) -> list[np.ndarray]:
    return [model_image(state, to_range_image(decode_scan(s, state.settings), spec), spec) for s in scans]


async def embed(state: ServiceState, spec: LidarSpec, scans: list[RawScan], clock: Clock) -> list[Embedded]:
    # Parsing and projecting a 100k-point scan takes tens of ms: off the event loop, like the encoder.
    images = await run_in_threadpool(_decode_all, state, spec, scans)
    clock.lap("decode")
    state.metrics.queue_depth.set(state.encoder.queue_depth + len(images))
    results = await state.encoder.encode_many(images)
    state.metrics.queue_depth.set(state.encoder.queue_depth)
    clock.lap("encode")
    return [Embedded(img, d, f) for img, (d, f) in zip(images, results, strict=True)]


def keyframe_public(record: MapRecord, kf: KeyframeRecord) -> KeyframePublic:
    return KeyframePublic(id=kf.id, map=record.name, pose=PoseOut.from_matrix(kf.pose),
                          timestamp=kf.timestamp,
                          robot_id=kf.robot_id, session_id=kf.session_id, tags=kf.tags, metadata=kf.metadata,
                          created_at=kf.created_at, has_range_image=kf.has_range_image,
                          model_checksum=kf.model_checksum)


async def add_keyframes(state: ServiceState, record: MapRecord, metas: list[KeyframeCreate],
                        embedded: list[Embedded]) -> list[KeyframeRecord]:
    """Durable insert, then the index. Both happen or, on a store failure, neither."""
    frames = [NewKeyframe(pose=m.pose.to_matrix(), timestamp=m.timestamp, robot_id=m.robot_id,
                          session_id=m.session_id, tags=m.tags, metadata=m.metadata, descriptor=e.descriptor,
                          column_features=codec.encode_features(e.features) if record.store_column_features
                          else b"",
                          range_image=codec.encode_range_image(e.image) if record.keep_range_images else None,
                          model_checksum=state.model.checksum)
              for m, e in zip(metas, embedded, strict=True)]
    if record.keep_range_images and frames:  # the key of the image as stored (after the codec)
        stored = np.stack([codec.decode_range_image(f.range_image) for f in frames])
        keys = await run_in_threadpool(ring_keys_of, stored, image_spec(state, spec_of(record)))
        frames = [replace(f, ring_key=key) for f, key in zip(frames, keys, strict=True)]
    try:
        added = await run_in_threadpool(state.store.add_keyframes, record.id, frames)
    except MapGone as exc:
        raise ApiError(404, "map_not_found", f"map {record.name!r} was deleted") from exc
    get_index(state, record).add(entry_of(kf) for kf in added)
    state.metrics.keyframes.labels(record.name).inc(len(added))
    return added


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


# ------------------------------------------------------------------------------------------------- re-embed
async def reembed(state: ServiceState, record: MapRecord) -> int:
    """New descriptors and features from the stored range images, written in one transaction.

    Refused (409, nothing written) when a keyframe has no stored range image: a map must never mix
    descriptors of two models.
    """
    spec = spec_of(record)
    check_geometry(state, spec)
    rows: list[Embedding] = []
    pending: list[tuple[int, np.ndarray]] = []

    async def flush() -> None:
        results = await state.encoder.encode_many([img for _, img in pending])
        rows.extend(Embedding(kid, d, codec.encode_features(f) if record.store_column_features else b"")
                    for (kid, _), (d, f) in zip(pending, results, strict=True))
        pending.clear()

    for kid, blob in state.store.iter_range_images(record.id):
        if blob is None:
            raise ApiError(409, "range_images_missing",
                           f"keyframe {kid} of map {record.name!r} has no stored range image, so the map "
                           "cannot be re-embedded")
        pending.append((kid, codec.decode_range_image(blob)))
        if len(pending) >= REEMBED_CHUNK:
            await flush()
    if pending:
        await flush()
    await run_in_threadpool(state.store.update_embeddings, record.id, rows, state.model.checksum)
    frames = with_ring_keys(state, record, list(state.store.iter_keyframes(record.id)))
    get_index(state, record).replace_all(entry_of(kf) for kf in frames)
    return len(rows)
