"""Re-embedding a map with the loaded model from its stored range images, in one transaction."""

from __future__ import annotations

import numpy as np
from starlette.concurrency import run_in_threadpool

from service import codec
from service.errors import ApiError
from service.indexing import entry_of
from service.maps import check_geometry, get_index, spec_of
from service.ring_keys import with_ring_keys
from service.state import ServiceState
from service.store.base import Embedding, MapRecord

REEMBED_CHUNK = 64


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
