"""The service's verbs, between the routers (HTTP) and the store / index / encoder.

Keyframes keep their column features (float16, zlib) so that the yaw of every hit comes from one
cross-correlation, with no extra forward pass; when the map keeps range images (the default) a map can
also be re-embedded with a new model, and queries re-rank the descriptor's best candidates by range-image
alignment (service/search.py).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
from starlette.concurrency import run_in_threadpool

from model.range_image import LidarSpec
from service import codec
from service.app import ServiceState
from service.decode import RawScan, decode_scan, to_range_image
from service.errors import ApiError
from service.index import Entry, MapIndex
from service.schemas import (
    KeyframeCreate,
    KeyframePublic,
    LidarGeometry,
    MapPublic,
    MapStats,
    PoseOut,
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
    spec = spec_of(record)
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
    want = (int(state.model.config.height), int(state.model.config.width))
    if spec.shape != want:
        raise ApiError(422, "geometry_mismatch",
                       f"the sensor makes {spec.beams}x{spec.width} range images, the model takes "
                       f"{want[0]}x{want[1]}; pick a matching geometry")


# ------------------------------------------------------------------------------------------------- embedding
def _decode_all(state: ServiceState, spec: LidarSpec, scans: list[RawScan]) -> list[np.ndarray]:
    return [to_range_image(decode_scan(s, state.settings), spec) for s in scans]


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
        keys = await run_in_threadpool(ring_keys_of, stored, spec_of(record))
        frames = [replace(f, ring_key=key) for f, key in zip(frames, keys, strict=True)]
    try:
        added = await run_in_threadpool(state.store.add_keyframes, record.id, frames)
    except MapGone as exc:
        raise ApiError(404, "map_not_found", f"map {record.name!r} was deleted") from exc
    get_index(state, record).add(entry_of(kf) for kf in added)
    state.metrics.keyframes.labels(record.name).inc(len(added))
    return added


# ------------------------------------------------------------------------------------------------- search
# The place search itself is service/search.py (the recogniser of model/recognition).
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
