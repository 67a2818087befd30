"""Keyframes: the durable insert (with the ring key of the stored image) then the index, and the public shape.

Keyframes keep their column features (float16, zlib) so that the yaw of every hit comes from one
cross-correlation, with no extra forward pass, and, when the map keeps range images (the default), the
compressed image, so that a map can be re-embedded with a new model and queries can be re-ranked by
range-image alignment.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from starlette.concurrency import run_in_threadpool

from model.recognition.candidates import ring_keys_of
from service import codec
from service.embedding import Embedded
from service.errors import ApiError
from service.indexing import entry_of
from service.maps import get_index, image_spec, spec_of
from service.schemas import KeyframeCreate, KeyframePublic, PoseOut
from service.state import ServiceState
from service.store.base import KeyframeRecord, MapGone, MapRecord, NewKeyframe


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
    new = get_index(state, record).add(entry_of(kf) for kf in added)  # 0 if the change feed came first
    state.metrics.keyframes.labels(record.name).inc(new)
    return added
