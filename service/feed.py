"""A replica's FAISS indexes kept in step with a shared store by following its change feed.

With PostgreSQL (service/store/postgres.py) several replicas write to one database; each keeps its own
indexes. Every write logs a change in its own transaction, numbered in commit order; this follower applies
the changes after its position to this replica's indexes, woken by NOTIFY and reading the log at least every
``feed_poll_s`` without one, so a missed notification only delays it. At start-up the position is taken
before the indexes are rebuilt from the store, and the changes after it are applied on top: every change is
idempotent against state that already holds it (an add of an indexed or a deleted keyframe is skipped, a
delete of an absent one is nothing), so the overlap is harmless and nothing between the two is lost.

A replica also applies its own writes directly when it answers them (read-your-writes); the feed then
replays them as no-ops.

Each replica also removes log rows older than ``feed_retention_s`` now and then. A follower whose position
is older than what was removed (it was stopped or cut off for longer) rebuilds every index from the store
and goes on from the log's head, as at start-up.
"""

from __future__ import annotations

import logging
import threading
import time

from service.indexing import entry_of, index_all, index_map
from service.maps import needs_reembed
from service.ring_keys import with_ring_keys
from service.state import ServiceState
from service.store.base import Change, ChangeFeed, ChangeKind, MapRecord

log = logging.getLogger("cctnet.feed")


class FeedFollower:
    """One thread per replica: read the changes after ``position``, apply them, wait, repeat."""

    def __init__(self, state: ServiceState, feed: ChangeFeed, position: int) -> None:
        self._state = state
        self._feed = feed
        self.position = position  # the last change applied
        self._caught_up_at: float | None = None  # monotonic start of the last read that reached the end
        self._pruned_at: float | None = None  # monotonic time of this replica's last prune
        self.rebuilds = 0  # full rebuilds after falling behind the log's retention
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cctnet-feed", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=self._state.settings.feed_poll_s + 5.0)
        self._feed.close()

    def caught_up(self) -> bool:
        """Whether everything committed before a read at most ``feed_stale_s`` ago has been applied."""
        at = self._caught_up_at
        return at is not None and time.monotonic() - at <= self._state.settings.feed_stale_s

    def catch_up(self) -> int:
        """Apply every change after ``position``; returns how many."""
        batch_size = self._state.settings.feed_batch
        applied = 0
        if self._feed.pruned_through() > self.position:  # changes this replica never saw are gone
            head = self._feed.head()
            log.warning("change feed: at %d, the log was pruned through %d; rebuilding every index",
                        self.position, self._feed.pruned_through())
            index_all(self._state)
            self.position = head
            self.rebuilds += 1
        while True:
            started = time.monotonic()
            batch = self._feed.changes_after(self.position, batch_size)
            for change in batch:
                apply_change(self._state, change)
                self.position = change.seq
            applied += len(batch)
            if len(batch) < batch_size:
                self._caught_up_at = started
                return applied

    def _run(self) -> None:
        poll_s = self._state.settings.feed_poll_s
        while not self._stop.is_set():
            try:
                self.catch_up()
                self._prune_now_and_then()
                self._feed.wait(poll_s)
            except Exception:  # noqa: BLE001 - the database may be away; keep following when it is back
                log.exception("change feed: retrying in %g s", poll_s)
                self._stop.wait(poll_s)


    def _prune_now_and_then(self) -> None:
        settings = self._state.settings
        now = time.monotonic()
        if settings.feed_retention_s <= 0 or (
                self._pruned_at is not None and now - self._pruned_at < settings.feed_prune_interval_s):
            return
        self._pruned_at = now
        removed = self._feed.prune(time.time() - settings.feed_retention_s)
        if removed:
            log.info("change feed: removed %d entries older than %g s", removed, settings.feed_retention_s)


def _current(state: ServiceState, change: Change) -> MapRecord | None:
    """The map the change is about, if it still exists under that name (else a later change covers it)."""
    record = state.store.get_map(change.map_name)
    return record if record is not None and record.id == change.map_id else None


def apply_change(state: ServiceState, change: Change) -> None:
    """Bring this replica's indexes to what the store held after ``change``, reading the store for the data
    (a row deleted since is not found, and its deletion comes later in the feed)."""
    kind = change.kind
    if kind in (ChangeKind.MAP_CREATED, ChangeKind.MAP_IMPORTED):
        if state.indexes.get(change.map_id) is None and (record := _current(state, change)) is not None:
            index_map(state, record)
        return
    if kind is ChangeKind.MAP_DELETED:
        state.indexes.drop(change.map_id)
        if state.store.get_map(change.map_name) is None:  # not a new map of the same name
            state.metrics.keyframes.remove(change.map_name)
        return
    index = state.indexes.get(change.map_id)
    if index is None:  # deleted (or not yet created here: its creation comes first in the feed)
        return
    if kind is ChangeKind.KEYFRAME_DELETED:
        removed = index.remove(change.keyframe_ids)
        if removed:
            state.metrics.keyframes.labels(change.map_name).dec(removed)
        return
    record = _current(state, change)
    if record is None:
        return
    if kind is ChangeKind.MAP_REEMBEDDED:
        if needs_reembed(state, record):  # re-embedded by a replica of another model: nothing to search
            index.replace_all([])
        else:
            frames = with_ring_keys(state, record, list(state.store.iter_keyframes(record.id)))
            index.replace_all(entry_of(kf) for kf in frames)
        return
    if kind is ChangeKind.KEYFRAMES_ADDED:
        if needs_reembed(state, record):  # this replica runs another model: the map stays unsearchable
            return
        found = state.store.get_keyframes(record.id, list(change.keyframe_ids))
        frames = with_ring_keys(state, record, [found[i] for i in change.keyframe_ids if i in found])
        added = index.add(entry_of(kf) for kf in frames)
        if added:
            state.metrics.keyframes.labels(record.name).inc(added)
        return
    raise ValueError(f"unknown change kind {kind!r}")  # pragma: no cover - ChangeKind is closed
