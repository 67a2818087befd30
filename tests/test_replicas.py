"""Two real replicas (uvicorn servers on loopback ports) on one PostgreSQL database: what one acknowledges
the other answers, deletes stay deleted on both, a SIGKILLed replica loses no acknowledged write while the
other keeps serving, and concurrent writers on both leave both indexes equal to the store.

Every wait is a poll with a deadline (liveness, not speed): bench/replicas.py measures the latency."""

from __future__ import annotations

import threading
import time

import httpx
import pytest

from tests.pg_util import fresh_database, postgres_or_skip
from tests.replica_util import (
    Replica,
    add_keyframe,
    eventually,
    indexed_ids,
    stored_ids,
)
from tests.service_util import TINY_GEOMETRY, make_checkpoint

pytestmark = pytest.mark.e2e
TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    postgres_or_skip()
    root = tmp_path_factory.mktemp("replicas")
    model = make_checkpoint(root / "tiny.pt")
    with fresh_database("replicas") as url:
        a, b = Replica(root, "a", model, url), Replica(root, "b", model, url)
        try:
            a.fork()
            b.fork()  # both start at once: both migrate, under the advisory lock
            a.wait_ready()
            b.wait_ready()
            yield a, b, url
        finally:
            a.close()
            b.close()


def _client(replica: Replica) -> httpx.Client:
    return httpx.Client(base_url=replica.url, timeout=TIMEOUT_S)


def test_readiness_reports_the_change_feed(replicas):
    a, b, _ = replicas
    for r in (a, b):
        body = httpx.get(f"{r.url}/readyz").json()
        assert body["ready"] is True and body["caught_up"] is True
        assert isinstance(body["feed_sequence"], int)


def test_what_one_replica_writes_the_other_answers(replicas):
    a, b, _ = replicas
    with _client(a) as ca, _client(b) as cb:
        assert ca.post("/v1/maps", json={"name": "shared", "geometry": TINY_GEOMETRY}).status_code == 201
        assert cb.get("/v1/maps/shared").status_code == 200  # one store: no wait
        eventually(lambda: indexed_ids(cb, "shared") == set(), what="B indexes the new map")
        ids = [add_keyframe(ca, "shared", seed).json()["id"] for seed in (1, 2, 3)]
        assert cb.get(f"/v1/maps/shared/keyframes/{ids[0]}").status_code == 200
        eventually(lambda: indexed_ids(cb, "shared") == set(ids), what="B answers A's keyframes")

        # a delete on B leaves A's index, and stays deleted on both while more writes come
        assert cb.delete(f"/v1/maps/shared/keyframes/{ids[0]}").status_code == 204
        eventually(lambda: indexed_ids(ca, "shared") == set(ids[1:]), what="A drops B's delete")
        later = add_keyframe(ca, "shared", 4).json()["id"]
        eventually(lambda: indexed_ids(cb, "shared") == {*ids[1:], later}, what="B gets the next write")
        assert ids[0] not in indexed_ids(ca, "shared")

        # snapshot on B, import on A: B indexes the imported map
        archive = cb.get("/v1/maps/shared/snapshot").content
        r = ca.post("/v1/maps/import", params={"name": "copy"}, content=archive,
                    headers={"Content-Type": "application/gzip"})
        assert r.status_code == 201, r.text
        copied = stored_ids(cb, "copy")
        assert len(copied) == 3
        eventually(lambda: indexed_ids(cb, "copy") == copied, what="B indexes the imported map")

        # a map deleted on A is gone from B's indexes too
        assert ca.delete("/v1/maps/copy").status_code == 204
        assert cb.get("/v1/maps/copy").status_code == 404
        eventually(lambda: httpx.get(f"{b.url}/readyz").json()["maps"] == httpx.get(f"{a.url}/readyz").json()[
            "maps"], what="B drops the deleted map's index")


def test_a_follower_that_loses_its_notifications_catches_up(replicas):
    """Cut every LISTEN connection of the database: the writes made meanwhile reach B by its catch-up read."""
    import psycopg

    a, b, url = replicas
    with _client(a) as ca, _client(b) as cb:
        assert ca.post("/v1/maps", json={"name": "quiet", "geometry": TINY_GEOMETRY}).status_code == 201
        eventually(lambda: indexed_ids(cb, "quiet") == set(), what="B indexes the new map")
        with psycopg.connect(url, autocommit=True) as conn:
            cut = conn.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = "
                               "current_database() AND query ILIKE 'LISTEN%%' AND pid <> pg_backend_pid()"
                               ).fetchall()
        assert len(cut) == 2  # one listener per replica
        kid = add_keyframe(ca, "quiet", 11).json()["id"]
        eventually(lambda: indexed_ids(cb, "quiet") == {kid}, what="B catches up without the notification")
        assert cb.get("/readyz").json()["caught_up"] is True


def test_concurrent_writers_on_both_replicas_leave_indexes_equal_to_the_store(replicas):
    a, b, _ = replicas
    errors: list[str] = []
    with _client(a) as ca:
        assert ca.post("/v1/maps", json={"name": "busy", "geometry": TINY_GEOMETRY}).status_code == 201

    def write(replica: Replica, wid: int) -> None:
        with _client(replica) as c:
            for i in range(6):
                r = add_keyframe(c, "busy", 1000 * wid + i)
                if r.status_code != 201:
                    errors.append(r.text)
                    return
                # every third one deleted again at once: the feed may bring the add to the other replica
                # before or after the delete
                if i % 3 == 2 and c.delete(f"/v1/maps/busy/keyframes/{r.json()['id']}").status_code != 204:
                    errors.append("delete refused")

    threads = [threading.Thread(target=write, args=(r, w)) for w, r in enumerate((a, b, a, b), start=1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    with _client(a) as ca, _client(b) as cb:
        store = stored_ids(ca, "busy")
        assert len(store) == 16  # 4 writers x 6, 2 deleted each
        eventually(lambda: indexed_ids(ca, "busy") == store and indexed_ids(cb, "busy") == store,
                   what="both indexes equal the store")
        assert ca.get("/v1/maps/busy").json()["stats"]["keyframes"] == 16


def test_a_map_reembedded_on_one_replica_is_searchable_on_the_others(replicas, tmp_path):
    """Replica C runs another model and writes a map; A and B cannot search it (409) until A re-embeds it
    with theirs, after which B, following the feed, answers from the new descriptors."""
    a, b, url = replicas
    c = Replica(tmp_path, "c", make_checkpoint(tmp_path / "other.pt", seed=1), url)
    try:
        c.start()
        with _client(a) as ca, _client(b) as cb, _client(c) as cc:
            assert cc.post("/v1/maps", json={"name": "old", "geometry": TINY_GEOMETRY}).status_code == 201
            for seed in (21, 22, 23):
                assert add_keyframe(cc, "old", seed).status_code == 201
            assert indexed_ids(cc, "old") == stored_ids(cc, "old")
            r = cb.post("/v1/maps/old/query", files={"scan": ("q.bin", b"\0" * 16)}, data={"meta": "{}"})
            assert r.status_code == 409 and r.json()["code"] == "map_needs_reembed"
            assert ca.post("/v1/maps/old/reembed").status_code == 200
            store = stored_ids(cb, "old")
            eventually(lambda: indexed_ids(cb, "old") == store, what="B searches the re-embedded map")
            r = cc.post("/v1/maps/old/query", files={"scan": ("q.bin", b"\0" * 16)}, data={"meta": "{}"})
            assert r.status_code == 409  # now C's model is the other one
    finally:
        c.close()


def test_sigkill_of_one_replica_during_writes_loses_no_acknowledged_write(replicas):
    a, b, _ = replicas
    with _client(b) as cb:
        assert cb.post("/v1/maps", json={"name": "crash", "geometry": TINY_GEOMETRY}).status_code == 201
    acked: dict[str, list[int]] = {"a": [], "b": []}
    failures: list[str] = []
    stop = threading.Event()

    def write(replica: Replica, base: int) -> None:
        with _client(replica) as c:
            seed = base
            while not stop.is_set():
                try:
                    r = add_keyframe(c, "crash", seed)
                except httpx.TransportError:
                    return  # the replica died under this request: unacknowledged
                if r.status_code != 201:
                    failures.append(r.text)
                    return
                acked[replica.name].append(r.json()["id"])
                seed += 1

    threads = [threading.Thread(target=write, args=(a, 10_000)),
               threading.Thread(target=write, args=(b, 20_000))]
    for t in threads:
        t.start()
    eventually(lambda: len(acked["a"]) >= 3, what="A acknowledges writes")
    a.kill()
    time.sleep(0.3)  # B keeps writing while A is down
    stop.set()
    for t in threads:
        t.join()
    assert failures == [] and acked["b"]
    with _client(b) as cb:
        assert cb.get("/readyz").status_code == 200  # B keeps serving
        store = stored_ids(cb, "crash")
        missing = set(acked["a"] + acked["b"]) - store
        assert not missing, f"acknowledged keyframes lost: {sorted(missing)}"
        eventually(lambda: indexed_ids(cb, "crash") == store, what="B's index equals the store")
    body = a.start()  # a restart rebuilds from the store and follows the feed again
    assert body["caught_up"] is True
    with _client(a) as ca:
        assert indexed_ids(ca, "crash") == stored_ids(ca, "crash")
