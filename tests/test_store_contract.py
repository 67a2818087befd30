"""One contract for every ``MapStore``: each test runs against SQLite and against PostgreSQL (a database of
its own on the local server, tests/pg_util.py; skipped with the reason where none is reachable)."""

from __future__ import annotations

import json
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np
import pytest

from service import codec
from service.store import sqlite as sqlite_store
from service.store.base import (
    Change,
    ChangeKind,
    Embedding,
    LastAdminKey,
    MapExists,
    MapGone,
    MapStore,
    NewClosure,
    NewKeyframe,
)
from tests.pg_util import fresh_database

DIM = 8
GEOMETRY = {"name": "tiny", "beams": 2, "width": 4, "fov_up_deg": 10.0, "fov_down_deg": 20.0,
            "max_range": 60.0}


@dataclass
class Backend:
    name: str
    open: Callable[[], MapStore]


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    with fresh_database("contract") as url:
        yield url


def _truncate(url: str) -> None:
    import psycopg

    with psycopg.connect(url, autocommit=True) as conn:
        conn.execute("TRUNCATE closures, keyframes, maps, api_keys, changes")
        conn.execute("UPDATE feed_state SET pruned_through = 0")


@pytest.fixture(params=["sqlite", "postgres"])
def backend(request, tmp_path) -> Iterator[Backend]:
    opened: list[MapStore] = []

    def track(store: MapStore) -> MapStore:
        opened.append(store)
        return store

    if request.param == "sqlite":
        yield Backend("sqlite", lambda: track(sqlite_store.SqliteMapStore(tmp_path / "db.sqlite3")))
    else:
        from service.store.postgres import PostgresMapStore

        url = request.getfixturevalue("postgres_url")
        store = PostgresMapStore(url)  # migrates a fresh database
        store.close()
        _truncate(url)
        yield Backend("postgres", lambda: track(PostgresMapStore(url)))
    for store in opened:
        store.close()


@pytest.fixture
def store(backend) -> MapStore:
    return backend.open()


def frame(i: int, image: bool = True, ring: bool = True, **changes) -> NewKeyframe:
    pose = np.eye(4)
    pose[:3, 3] = [i, 2.0 * i, 0.5]
    pose[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    f = NewKeyframe(pose=pose, timestamp=float(i) + 0.25, robot_id=f"robot-{i}", session_id="s1",
                    tags=["x", f"t{i}"], metadata={"i": i, "nested": {"ü": [1, 2.5, None]}},
                    descriptor=np.arange(DIM, dtype=np.float32) + i,
                    column_features=codec.encode_features(np.full((2, 4), i)),
                    range_image=codec.encode_range_image(np.full((2, 4), 3.0 + i)) if image else None,
                    model_checksum="m1", ring_key=np.full(3, i, np.float32) if ring else None)
    return replace(f, **changes)


def new_map(store: MapStore, name: str = "town", **kw):
    args = {"geometry": GEOMETRY, "index_kind": "flat", "description": "d", "keep_range_images": True,
            "model_checksum": "m1", **kw}
    return store.create_map(name, args.pop("geometry"), args.pop("index_kind"), args.pop("description"),
                            args.pop("keep_range_images"), args.pop("model_checksum"), **args)


# ----------------------------------------------------------------------------------------------- maps
def test_create_and_get_map(store):
    m = new_map(store, index_kind="hnsw", keep_range_images=False, store_column_features=False)
    got = store.get_map("town")
    assert got == m
    assert (got.geometry, got.index_kind, got.description, got.keep_range_images, got.model_checksum,
            got.store_column_features) == (GEOMETRY, "hnsw", "d", False, "m1", False)
    assert got.created_at > 0
    assert store.get_map("nowhere") is None
    with pytest.raises(MapExists):
        new_map(store)
    assert store.map_stats(m.id) == (0, 0)


def test_list_maps_in_byte_order_with_cursor(store):
    names = ["b", "a_b", "a-b", "a.b", "a0", "ab"]
    for n in names:
        new_map(store, n)
    expected = sorted(names, key=lambda s: s.encode())  # '-' < '.' < digits < '_' < letters
    assert [m.name for m in store.list_maps(None, 100)] == expected
    assert [m.name for m in store.list_maps(None, 2)] == expected[:2]
    assert [m.name for m in store.list_maps(expected[1], 3)] == expected[2:5]
    assert store.list_maps(expected[-1], 10) == []


def test_delete_map_removes_its_keyframes_only(store):
    a, b = new_map(store, "a"), new_map(store, "b")
    ka = store.add_keyframes(a.id, [frame(0), frame(1)])
    kb = store.add_keyframes(b.id, [frame(2)])
    store.delete_map(a.id)
    assert store.get_map("a") is None
    assert store.map_stats(a.id) == (0, 0)
    assert store.get_keyframes(a.id, [k.id for k in ka]) == {}
    assert store.get_column_features([k.id for k in ka]) == {}
    assert list(store.get_keyframes(b.id, [kb[0].id])) == [kb[0].id]
    store.delete_map(a.id)  # again: nothing happens


def test_map_stats_counts_the_stored_bytes(store):
    m = new_map(store)
    frames = [frame(0), frame(1, image=False)]
    store.add_keyframes(m.id, frames)
    expected = sum(DIM * 4 + len(f.column_features) + (len(f.range_image) if f.range_image else 0) + 128
                   + len(json.dumps(f.metadata).encode()) + len(json.dumps(f.tags).encode()) for f in frames)
    assert store.map_stats(m.id) == (2, expected)


# ----------------------------------------------------------------------------------------------- keyframes
def test_add_keyframes_round_trips_every_field(store):
    m = new_map(store)
    frames = [frame(0), frame(1, image=False, ring=False)]
    added = store.add_keyframes(m.id, frames)
    assert [k.id for k in added] == sorted(k.id for k in added) and len({k.id for k in added}) == 2
    for f, k in zip(frames, added, strict=True):
        got = store.get_keyframe(m.id, k.id)
        assert got.map_id == m.id and got.created_at > 0
        np.testing.assert_array_equal(got.pose, f.pose)
        np.testing.assert_array_equal(got.descriptor, f.descriptor)
        assert got.descriptor.dtype == np.float32 and got.pose.dtype == np.float64
        assert (got.timestamp, got.robot_id, got.session_id, got.tags, got.metadata, got.model_checksum) == (
            f.timestamp, f.robot_id, f.session_id, f.tags, f.metadata, f.model_checksum)
        assert got.has_range_image == (f.range_image is not None)
        if f.ring_key is None:
            assert got.ring_key is None
        else:
            np.testing.assert_array_equal(got.ring_key, f.ring_key)
        np.testing.assert_array_equal(k.descriptor, got.descriptor)  # what add_keyframes returned
    assert store.add_keyframes(m.id, []) == []


def test_ids_are_global_and_increase(store):
    a, b = new_map(store, "a"), new_map(store, "b")
    ids = [k.id for k in store.add_keyframes(a.id, [frame(0), frame(1)])]
    ids += [k.id for k in store.add_keyframes(b.id, [frame(2)])]
    ids += [k.id for k in store.add_keyframes(a.id, [frame(3)])]
    assert ids == sorted(ids) and len(set(ids)) == 4
    store.delete_keyframe(a.id, ids[-1])
    assert store.add_keyframes(a.id, [frame(4)])[0].id > ids[-1]  # a deleted id is never handed out again


def test_add_keyframes_to_a_deleted_map_is_refused(store):
    m = new_map(store)
    store.delete_map(m.id)
    with pytest.raises(MapGone):
        store.add_keyframes(m.id, [frame(0)])


def test_a_failed_batch_writes_nothing(store):
    m = new_map(store)
    bad = frame(1, metadata={"x": object()})  # not JSON-serialisable
    with pytest.raises(TypeError):
        store.add_keyframes(m.id, [frame(0), bad])
    assert store.map_stats(m.id) == (0, 0)


def test_create_map_with_keyframes_is_one_transaction(store):
    m = new_map(store, "copy", keyframes=[frame(0), frame(1)])
    assert [k.timestamp for k in store.iter_keyframes(m.id)] == [0.25, 1.25]
    with pytest.raises(TypeError):
        new_map(store, "half", keyframes=[frame(0), frame(1, metadata={"x": object()})])
    assert store.get_map("half") is None


def test_create_map_with_closures_resolves_row_indices_in_its_transaction(backend):
    store = backend.open()
    m = new_map(store, "copy", keyframes=[frame(0), frame(1), frame(2)],
                closures=[closure(2, 0), closure(1, 2, overlap=0.8)])
    ids = [k.id for k in store.iter_keyframes(m.id)]
    assert [(c.keyframe_id, c.matched_id, c.verified_overlap) for c in store.list_closures(m.id, 0, 10)] == [
        (ids[2], ids[0], 0.5), (ids[1], ids[2], 0.8)]
    with pytest.raises(ValueError):  # an index past the keyframes: nothing of the map is written
        new_map(store, "half", keyframes=[frame(0)], closures=[closure(1, 0)])
    assert store.get_map("half") is None
    store.close()


def test_get_list_and_iterate_keyframes(store, monkeypatch):
    a, b = new_map(store, "a"), new_map(store, "b")
    ka = store.add_keyframes(a.id, [frame(i) for i in range(5)])
    kb = store.add_keyframes(b.id, [frame(9)])
    ids = [k.id for k in ka]
    assert store.get_keyframe(b.id, ids[0]) is None  # another map's keyframe
    assert store.get_keyframe(a.id, kb[0].id + 1000) is None
    assert sorted(store.get_keyframes(a.id, [ids[1], ids[3], kb[0].id, 10**12])) == [ids[1], ids[3]]
    assert [k.id for k in store.list_keyframes(a.id, 0, 2)] == ids[:2]
    assert [k.id for k in store.list_keyframes(a.id, ids[1], 10)] == ids[2:]
    from service.store import postgres

    monkeypatch.setattr(sqlite_store, "ITER_CHUNK", 2)
    monkeypatch.setattr(postgres, "ITER_CHUNK", 2)
    assert [k.id for k in store.iter_keyframes(a.id)] == ids
    assert sorted(store.get_keyframes(a.id, ids)) == ids
    assert [kid for kid, _ in store.iter_range_images(a.id)] == ids


def test_delete_keyframe(store):
    a, b = new_map(store, "a"), new_map(store, "b")
    k = store.add_keyframes(a.id, [frame(0), frame(1)])
    assert store.delete_keyframe(b.id, k[0].id) is False  # not that map's
    assert store.delete_keyframe(a.id, k[0].id) is True
    assert store.delete_keyframe(a.id, k[0].id) is False
    assert store.get_keyframe(a.id, k[0].id) is None
    assert [x.id for x in store.iter_keyframes(a.id)] == [k[1].id]
    assert store.map_stats(a.id)[0] == 1


def test_blobs(store):
    m = new_map(store)
    frames = [frame(0), frame(1, image=False)]
    k = store.add_keyframes(m.id, frames)
    assert store.get_column_features([k[0].id, k[1].id, 10**12]) == {
        k[0].id: frames[0].column_features, k[1].id: frames[1].column_features}
    assert store.get_range_images([k[0].id, k[1].id]) == {k[0].id: frames[0].range_image, k[1].id: None}
    assert list(store.iter_range_images(m.id)) == [(k[0].id, frames[0].range_image), (k[1].id, None)]


def test_set_ring_keys(store):
    m = new_map(store)
    k = store.add_keyframes(m.id, [frame(0, ring=False), frame(1, ring=False)])
    store.set_ring_keys({k[0].id: np.array([1.5, 2.5], np.float32), 10**12: np.zeros(2, np.float32)})
    np.testing.assert_array_equal(store.get_keyframe(m.id, k[0].id).ring_key, [1.5, 2.5])
    assert store.get_keyframe(m.id, k[1].id).ring_key is None
    store.set_ring_keys({})


def test_update_embeddings(store):
    m = new_map(store)
    k = store.add_keyframes(m.id, [frame(0), frame(1)])
    store.update_embeddings(m.id, [Embedding(k[0].id, np.full(DIM, 7, np.float32), b"feat")], "m2")
    assert store.get_map("town").model_checksum == "m2"
    got = store.get_keyframe(m.id, k[0].id)
    np.testing.assert_array_equal(got.descriptor, np.full(DIM, 7, np.float32))
    assert got.model_checksum == "m2"
    assert store.get_column_features([k[0].id]) == {k[0].id: b"feat"}
    assert store.get_keyframe(m.id, k[1].id).model_checksum == "m1"  # not in the rows


def test_snapshot_rows(store):
    m = new_map(store)
    frames = [frame(0), frame(1, image=False)]
    k = store.add_keyframes(m.id, frames)
    rows = store.snapshot_rows(m.id)
    assert rows.map == m
    assert [(r.id, c, img) for r, c, img in rows.keyframes] == [
        (k[0].id, frames[0].column_features, frames[0].range_image),
        (k[1].id, frames[1].column_features, None)]
    with pytest.raises(KeyError):
        store.snapshot_rows(m.id + 1000)


# ----------------------------------------------------------------------------------------------- closures
def closure(new: int, old: int, overlap: float = 0.5, rmse: float | None = None) -> NewClosure:
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 0.0]
    return NewClosure(keyframe_id=new, matched_id=old, relative_pose=pose, information=np.eye(6) * 7.0,
                      yaw_deg=3.0, verified_overlap=overlap, fitness_rmse_m=rmse, similarity=0.9)


def test_closures(backend):
    store = backend.open()
    town, other = new_map(store, "town"), new_map(store, "other")
    a, b, gone = (k.id for k in store.add_keyframes(town.id, [frame(0), frame(1), frame(2)]))
    (elsewhere,) = (k.id for k in store.add_keyframes(other.id, [frame(9)]))
    assert store.delete_keyframe(town.id, gone)
    added = store.add_closures(town.id, [closure(b, a), closure(gone, a), closure(b, elsewhere),
                                         closure(a, b, overlap=0.7, rmse=0.05)])
    # a closure naming a deleted keyframe or another map's is skipped; ids in list order
    assert [(c.keyframe_id, c.matched_id) for c in added] == [(b, a), (a, b)]
    assert added[0].id < added[1].id and all(c.map_id == town.id for c in added)
    assert store.add_closures(town.id, []) == []
    store.close()
    store = backend.open()
    first, second = store.list_closures(town.id, 0, 10)
    assert (first.id, first.created_at, second.id) == (added[0].id, added[0].created_at, added[1].id)
    assert (first.yaw_deg, first.verified_overlap, first.similarity) == (3.0, 0.5, 0.9)
    assert (first.fitness_rmse_m, second.fitness_rmse_m) == (None, 0.05)
    np.testing.assert_array_equal(first.information, np.eye(6) * 7.0)
    assert first.relative_pose[:3, 3].tolist() == [1.0, 2.0, 0.0]
    assert [c.id for c in store.list_closures(town.id, first.id, 10)] == [second.id]
    assert [c.id for c in store.list_closures(town.id, 0, 1)] == [first.id]
    assert store.list_closures(other.id, 0, 10) == []
    assert store.delete_keyframe(town.id, a)  # a closure goes with either of its keyframes
    assert store.list_closures(town.id, 0, 10) == []
    store.add_closures(town.id, [closure(b, store.add_keyframes(town.id, [frame(5)])[0].id)])
    store.delete_map(town.id)  # and with its map
    assert store.list_closures(town.id, 0, 10) == []


# ----------------------------------------------------------------------------------------------- api keys
def test_api_keys(store):
    admin = store.add_api_key("ops", "admin", "h1")
    reader = store.add_api_key("robot", "read", "h2")
    assert store.find_api_key("h1") == admin and store.find_api_key("nope") is None
    assert (admin.name, admin.role, admin.key_hash) == ("ops", "admin", "h1") and admin.created_at > 0
    assert store.list_api_keys() == [admin, reader]
    with pytest.raises(LastAdminKey):
        store.delete_api_key(admin.id)
    assert store.delete_api_key(reader.id) is True
    assert store.delete_api_key(reader.id) is False
    second = store.add_api_key("ops2", "admin", "h3")
    assert store.delete_api_key(admin.id) is True
    assert store.list_api_keys() == [second]


def test_concurrent_deletes_keep_one_admin_key(backend):
    stores = [backend.open(), backend.open()]
    keys = [stores[0].add_api_key(f"a{i}", "admin", f"h{i}") for i in range(2)]
    barrier = threading.Barrier(2)
    outcome: list[str] = []

    def delete(store: MapStore, key_id: int) -> None:
        barrier.wait()
        try:
            outcome.append("deleted" if store.delete_api_key(key_id) else "missing")
        except LastAdminKey:
            outcome.append("refused")

    threads = [threading.Thread(target=delete, args=(s, k.id)) for s, k in zip(stores, keys, strict=True)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(outcome) == ["deleted", "refused"]
    assert len(stores[0].list_api_keys()) == 1


# ----------------------------------------------------------------------------------------------- durability
def test_everything_survives_reopening(backend):
    store = backend.open()
    m = new_map(store)
    k = store.add_keyframes(m.id, [frame(0), frame(1)])
    store.add_api_key("ops", "admin", "h1")
    store.close()
    again = backend.open()
    assert again.get_map("town") == m
    assert [x.id for x in again.iter_keyframes(m.id)] == [x.id for x in k]
    assert again.find_api_key("h1") is not None


# ----------------------------------------------------------------------------------------------- change feed
def test_sqlite_has_no_change_feed(tmp_path):
    store = sqlite_store.SqliteMapStore(tmp_path / "db.sqlite3")
    assert store.open_change_feed() is None
    store.close()


@pytest.fixture
def pg_store(postgres_url) -> Iterator[MapStore]:
    from service.store.postgres import PostgresMapStore

    store = PostgresMapStore(postgres_url)
    _truncate(postgres_url)
    yield store
    store.close()


def test_every_index_changing_write_is_logged_in_order(pg_store):
    store = pg_store
    feed = store.open_change_feed()
    start = feed.head()
    m = new_map(store)
    k = store.add_keyframes(m.id, [frame(0), frame(1)])
    store.delete_keyframe(m.id, k[0].id)
    store.delete_keyframe(m.id, k[0].id)  # nothing deleted: nothing logged
    store.update_embeddings(m.id, [], "m2")
    store.set_ring_keys({k[1].id: np.zeros(3, np.float32)})  # derived data: not logged
    imported = new_map(store, "copy", keyframes=[frame(5)])
    store.add_api_key("ops", "admin", "h")  # not index data
    store.delete_map(m.id)
    with pytest.raises(MapExists):
        new_map(store, "copy")
    changes = feed.changes_after(start, 100)
    assert [c.seq for c in changes] == sorted(c.seq for c in changes)
    assert [(c.kind, c.map_id, c.map_name) for c in changes] == [
        (ChangeKind.MAP_CREATED, m.id, "town"), (ChangeKind.KEYFRAMES_ADDED, m.id, "town"),
        (ChangeKind.KEYFRAME_DELETED, m.id, "town"), (ChangeKind.MAP_REEMBEDDED, m.id, "town"),
        (ChangeKind.MAP_IMPORTED, imported.id, "copy"), (ChangeKind.MAP_DELETED, m.id, "town")]
    assert changes[1].keyframe_ids == (k[0].id, k[1].id)
    assert changes[2].keyframe_ids == (k[0].id,)
    assert len(changes[4].keyframe_ids) == 1
    assert feed.head() == changes[-1].seq
    assert feed.changes_after(changes[1].seq, 2) == changes[2:4]
    feed.close()


def test_notification_wakes_a_waiting_feed(pg_store):
    store = pg_store
    feed = store.open_change_feed()
    assert feed.wait(0.1) is True  # the first call subscribes, and says "read now"
    assert feed.wait(0.05) is False  # nothing happened
    woke: list[bool] = []
    waiter = threading.Thread(target=lambda: woke.append(feed.wait(30.0)))
    waiter.start()
    new_map(store)
    waiter.join(timeout=30)
    assert woke == [True]
    feed.close()


def test_sequence_numbers_follow_commit_order(pg_store):
    """A follower that advances past every change it reads never misses one committed later with a smaller
    number: concurrent writers, a reader polling meanwhile; afterwards the log holds nothing it skipped."""
    store = pg_store
    maps = [new_map(store, f"m{i}") for i in range(4)]
    feed = store.open_change_feed()
    start = feed.head()
    seen: list[Change] = []
    done = threading.Event()

    def write(m) -> None:
        for i in range(15):
            store.add_keyframes(m.id, [frame(i)])

    def follow() -> None:
        last = start
        while True:
            finished = done.is_set()
            for c in feed.changes_after(last, 1000):
                seen.append(c)
                last = c.seq
            if finished:
                return

    reader = threading.Thread(target=follow)
    reader.start()
    writers = [threading.Thread(target=write, args=(m,)) for m in maps]
    for w in writers:
        w.start()
    for w in writers:
        w.join()
    done.set()
    reader.join()
    assert [c.seq for c in seen] == [c.seq for c in feed.changes_after(start, 1000)]
    assert len(seen) == 60
    feed.close()


def test_replicas_starting_together_migrate_once():
    import psycopg

    from service.store.postgres import MIGRATIONS, PostgresMapStore

    with fresh_database("migrate") as url:
        errors: list[BaseException] = []
        opened: list[MapStore] = []
        barrier = threading.Barrier(3)

        def start() -> None:
            barrier.wait()
            try:
                opened.append(PostgresMapStore(url))
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [threading.Thread(target=start) for _ in range(3)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for s in opened:
            s.close()
        assert errors == [] and len(opened) == 3
        with psycopg.connect(url) as conn:
            versions = [r[0] for r in conn.execute("SELECT version FROM schema_migrations ORDER BY version")]
        assert versions == [v for v, _ in MIGRATIONS]


def test_the_store_survives_the_server_dropping_its_connections(pg_store, postgres_url):
    """A database restart or failover drops every connection: the next calls get fresh ones."""
    import psycopg

    new_map(pg_store)
    with psycopg.connect(postgres_url, autocommit=True) as conn:
        dropped = conn.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = "
                               "current_database() AND pid <> pg_backend_pid()").fetchall()
    assert dropped
    assert pg_store.get_map("town") is not None
    assert len(pg_store.add_keyframes(pg_store.get_map("town").id, [frame(0)])) == 1


def test_pruning_removes_a_prefix_of_the_log(pg_store):
    import time

    feed = pg_store.open_change_feed()
    new_map(pg_store, "a")
    first = feed.head()
    cutoff = time.time()
    time.sleep(0.01)
    b = new_map(pg_store, "b")
    assert feed.pruned_through() == 0 and feed.prune(cutoff - 3600) == 0
    assert feed.prune(cutoff) == 1
    assert feed.pruned_through() == first
    assert [c.map_id for c in feed.changes_after(0, 10)] == [b.id]
    last = feed.head()
    assert feed.prune(time.time() + 1) == 1
    assert feed.changes_after(0, 10) == [] and feed.pruned_through() == last
    assert feed.head() == last  # an empty log still starts followers where it had got to
    feed.close()
