"""A map's FAISS index built from the store: at start-up, when a map is created or imported.

The store is the source of truth; the index holds, per keyframe, what search filters and ranks by
(``entry_of``). Keyframes' ring keys missing from the store are filled in from their range images
(``service.ring_keys.with_ring_keys``).
"""

from __future__ import annotations

import numpy as np

from service.errors import ApiError
from service.index import Entry
from service.maps import needs_reembed
from service.ring_keys import with_ring_keys
from service.state import ServiceState
from service.store.base import KeyframeRecord, MapRecord

MAP_PAGE = 256  # maps listed at a time while indexing them all


def entry_of(kf: KeyframeRecord) -> Entry:
    return Entry(kf.id, kf.descriptor, kf.pose[:3, 3].copy(), kf.timestamp, kf.session_id, kf.ring_key,
                 np.array(kf.pose[:2, :2], dtype=np.float64))


def index_map(state: ServiceState, record: MapRecord) -> None:
    """(Re)build one map's index from the store. Maps of another model stay empty until re-embedded."""
    index = state.indexes.create(record.id, record.index_kind)
    if not needs_reembed(state, record):
        frames = list(state.store.iter_keyframes(record.id))
        index.add(entry_of(kf) for kf in with_ring_keys(state, record, frames))
    state.metrics.keyframes.labels(record.name).set(state.store.map_stats(record.id)[0])


def index_all(state: ServiceState) -> None:
    """(Re)build the index of every map in the store, and drop the indexes of maps it no longer has (at
    start-up; and when a replica fell so far behind that the change log no longer reaches back to it)."""
    seen: set[int] = set()
    after = None
    while True:
        page = state.store.list_maps(after, MAP_PAGE)
        for record in page:
            index_map(state, record)
            seen.add(record.id)
        if len(page) < MAP_PAGE:
            break
        after = page[-1].name
    for map_id in set(state.indexes.total()) - seen:
        state.indexes.drop(map_id)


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
