"""Concurrency on one map, against a real server: inserts, queries, gets and deletes at the same time.

A query that starts after a delete was acknowledged must never return the deleted keyframe (queries in
flight while the delete happens may or may not see it), a GET of it must be a 404, nothing may answer 5xx,
and at the end the map holds exactly the inserted minus the deleted keyframes. A map deleted under
traffic answers 404 to the requests that arrive after it, never 5xx.
"""

from __future__ import annotations

import json
import random
import threading
import time
from dataclasses import dataclass, field

import httpx
import numpy as np
import pytest

from service.process import ServiceProcess
from tests.service_util import TINY_GEOMETRY, make_checkpoint, pose_at, synthetic_scan

pytestmark = pytest.mark.e2e

MAP = "busy"
INITIAL = 40
DURATION_S = 6.0
K = 60  # most of the map in every answer, so a stale deleted keyframe would show
SCAN_POINTS = 800
TIMEOUT_S = 30.0
OK = {200, 201, 204, 404}
MAP_DELETE_TRIALS = 3
MAP_DELETE_CLIENTS = 8
MAP_DELETE_AFTER_S = 0.7


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("concurrency")
    with ServiceProcess(root / "data", make_checkpoint(root / "tiny.pt"),
                        extra_env={"CCTNET_BATCH_MAX_WAIT_MS": "2"}) as svc:
        yield svc


def _scan(seed: int) -> bytes:
    return np.ascontiguousarray(synthetic_scan(seed, SCAN_POINTS), dtype="<f4").tobytes()


def _insert(c: httpx.Client, name: str, seed: int) -> httpx.Response:
    meta = {"pose": pose_at(float(seed), 0.0), "metadata": {"seed": seed}}
    return c.post(f"/v1/maps/{name}/keyframes", files={"scan": ("s.bin", _scan(seed))},
                  data={"meta": json.dumps(meta)})


@dataclass
class Log:
    lock: threading.Lock = field(default_factory=threading.Lock)
    seeds: dict[int, int] = field(default_factory=dict)  # keyframe id -> seed (every acknowledged insert)
    deleted_at: dict[int, float] = field(default_factory=dict)  # keyframe id -> when the 204 arrived
    queries: list[tuple[float, list[int]]] = field(default_factory=list)  # (start time, hit ids)
    gets: list[tuple[float, int, int]] = field(default_factory=list)  # (start time, id, status)
    bad: list[str] = field(default_factory=list)  # 5xx, transport errors, unexpected statuses


def _run_threads(targets, duration_s: float) -> None:
    stop = threading.Event()
    threads = [threading.Thread(target=t, args=(stop,)) for t in targets]
    for t in threads:
        t.start()
    time.sleep(duration_s)
    stop.set()
    for t in threads:
        t.join(timeout=TIMEOUT_S)
    assert not any(t.is_alive() for t in threads)


def _guarded(url: str, log: Log, fn):  # noqa: ANN202 - a thread target
    """Run ``fn(client, rng)`` until stopped; a transport error or a malformed answer is logged as bad."""

    def loop(stop: threading.Event) -> None:
        with httpx.Client(base_url=url, timeout=TIMEOUT_S) as c:
            rng = random.Random(id(stop) ^ hash(fn.__name__))
            while not stop.is_set():
                try:
                    fn(c, rng)
                except (httpx.HTTPError, KeyError, ValueError) as exc:
                    with log.lock:
                        log.bad.append(f"{fn.__name__}: {type(exc).__name__} {exc}")
                    return

    return loop


def test_inserts_queries_deletes_never_return_a_deleted_keyframe(service):
    log = Log()
    next_seed = iter(range(1000, 10**6))
    seed_lock = threading.Lock()
    with httpx.Client(base_url=service.url, timeout=TIMEOUT_S) as c:
        assert c.post("/v1/maps", json={"name": MAP, "geometry": TINY_GEOMETRY}).status_code == 201
        for seed in range(INITIAL):
            r = _insert(c, MAP, seed)
            assert r.status_code == 201
            log.seeds[r.json()["id"]] = seed

    def check(r: httpx.Response, expected: set[int], what: str) -> bool:
        if r.status_code not in expected:
            with log.lock:
                log.bad.append(f"{what}: {r.status_code} {r.text[:200]}")
            return False
        return True

    def inserter(c: httpx.Client, rng: random.Random) -> None:
        with seed_lock:
            seed = next(next_seed)
        r = _insert(c, MAP, seed)
        if check(r, {201}, "insert"):
            with log.lock:
                log.seeds[r.json()["id"]] = seed

    def deleter(c: httpx.Client, rng: random.Random) -> None:
        with log.lock:
            alive = [i for i in log.seeds if i not in log.deleted_at]
        if len(alive) <= INITIAL // 4:
            time.sleep(0.01)
            return
        kid = rng.choice(alive)
        r = c.delete(f"/v1/maps/{MAP}/keyframes/{kid}")
        if check(r, {204, 404}, "delete") and r.status_code == 204:
            with log.lock:
                log.deleted_at[kid] = time.monotonic()

    def querier(c: httpx.Client, rng: random.Random) -> None:
        with log.lock:
            seed = rng.choice(list(log.seeds.values()))
        start = time.monotonic()
        r = c.post(f"/v1/maps/{MAP}/query", files={"scan": ("q.bin", _scan(seed))},
                   data={"meta": json.dumps({"k": K})})
        if check(r, {200}, "query"):
            with log.lock:
                log.queries.append((start, [h["keyframe_id"] for h in r.json()["hits"]]))

    def getter(c: httpx.Client, rng: random.Random) -> None:
        with log.lock:
            kid = rng.choice(list(log.seeds))
        start = time.monotonic()
        r = c.get(f"/v1/maps/{MAP}/keyframes/{kid}")
        if check(r, {200, 404}, "get"):
            with log.lock:
                log.gets.append((start, kid, r.status_code))

    workers = [inserter, inserter, deleter, deleter, querier, querier, querier, getter]
    _run_threads([_guarded(service.url, log, w) for w in workers], DURATION_S)

    assert not log.bad, log.bad[:10]
    stale = [(kid, t) for t, hits in log.queries for kid in hits
             if kid in log.deleted_at and log.deleted_at[kid] < t]
    assert not stale, f"queries returned keyframes deleted before they started: {stale[:10]}"
    stale_gets = [(kid, s) for t, kid, s in log.gets if kid in log.deleted_at and log.deleted_at[kid] < t
                  and s != 404]
    assert not stale_gets, stale_gets[:10]
    assert len(log.deleted_at) > 0 and len(log.queries) > 0 and len(log.seeds) > INITIAL

    alive = {i for i in log.seeds if i not in log.deleted_at}
    with httpx.Client(base_url=service.url, timeout=TIMEOUT_S) as c:
        r = c.get(f"/v1/maps/{MAP}/keyframes", params={"limit": 500})
        listed = {f["id"] for f in r.json()["items"]}
        assert listed == alive and r.json()["next_cursor"] is None
        # The index agrees with the store: a query of every live keyframe's scan finds it, and never a
        # deleted one.
        for kid in random.Random(0).sample(sorted(alive), min(8, len(alive))):
            r = c.post(f"/v1/maps/{MAP}/query", files={"scan": ("q.bin", _scan(log.seeds[kid]))},
                       data={"meta": json.dumps({"k": 100})})
            sims = {h["keyframe_id"]: h["similarity"] for h in r.json()["hits"]}
            assert set(sims) == alive if len(alive) <= 100 else set(sims) <= alive
            assert sims[kid] == pytest.approx(1.0, abs=1e-4)
            assert sims[kid] == pytest.approx(max(sims.values()))
    print(f"\nconcurrency: {len(log.seeds)} inserted, {len(log.deleted_at)} deleted, {len(log.queries)} "
          f"queries, {len(log.gets)} gets, 0 stale answers, 0 errors")


def test_map_deleted_under_traffic_answers_404_not_5xx(service):
    """Found: inserts in flight when the map went away hit the foreign key (IntegrityError), a read-back after
    the commit (KeyError) or the dropped index ("index_missing"): all 500s. Now 404 ``map_not_found``."""
    log = Log()
    counter = iter(range(10**6, 2 * 10**6))
    lock = threading.Lock()
    for trial in range(MAP_DELETE_TRIALS):
        name = f"doomed-{trial}"
        with httpx.Client(base_url=service.url, timeout=TIMEOUT_S) as c:
            assert c.post("/v1/maps", json={"name": name, "geometry": TINY_GEOMETRY}).status_code == 201
            assert _insert(c, name, 0).status_code == 201

        def traffic(c: httpx.Client, rng: random.Random, name=name) -> None:
            with lock:
                seed = next(counter)
            kind = rng.randrange(3)
            if kind == 0:
                r = _insert(c, name, seed)
            else:
                path = f"/v1/maps/{name}/" + ("query" if kind == 1 else "localize")
                meta = {"k": 3} if kind == 1 else {"k": 3, "pose": pose_at(0.0, 0.0)}
                r = c.post(path, files={"scan": ("q.bin", _scan(seed))}, data={"meta": json.dumps(meta)})
            if r.status_code not in OK or (r.status_code == 404 and r.json()["code"] != "map_not_found"):
                with log.lock:
                    log.bad.append(f"{r.request.url.path}: {r.status_code} {r.text[:200]}")

        def killer(stop: threading.Event, name=name) -> None:
            time.sleep(MAP_DELETE_AFTER_S)
            with httpx.Client(base_url=service.url, timeout=TIMEOUT_S) as c:
                r = c.delete(f"/v1/maps/{name}")
                if r.status_code != 204:
                    log.bad.append(f"map delete: {r.status_code}")

        workers = [_guarded(service.url, log, traffic) for _ in range(MAP_DELETE_CLIENTS)]
        _run_threads([*workers, killer], 2 * MAP_DELETE_AFTER_S)
        assert not log.bad, log.bad[:10]
        with httpx.Client(base_url=service.url, timeout=TIMEOUT_S) as c:
            assert c.get(f"/v1/maps/{name}").status_code == 404
    with httpx.Client(base_url=service.url, timeout=TIMEOUT_S) as c:
        name = "doomed-0"
        assert c.post("/v1/maps", json={"name": name, "geometry": TINY_GEOMETRY}).status_code == 201
        assert c.get(f"/v1/maps/{name}").json()["stats"]["keyframes"] == 0
        r = c.post(f"/v1/maps/{name}/query", files={"scan": ("q.bin", _scan(1))}, data={"meta": "{}"})
        assert r.status_code == 200 and r.json()["hits"] == []  # the old map's index did not leak in


LOAD_CLIENTS = 16
# A 60 s warm-up, then 3 minutes, and the limit is on the RSS growth from the idle moment before the
# measured load to the idle moment after it (bench.load.idle_drift_mib_per_min). With re-ranking on, samples
# under load swing by +-40 MiB, so a slope over every sample measures the swing, not a leak; idle to idle,
# with the deployment's malloc settings, a 6-minute run grew 388 -> 402 MiB while its per-minute floor stayed
# at 531-560 MiB (docs/reliability.md, the slow load test).
LOAD_WARMUP_S = 60.0
LOAD_DURATION_S = 180.0
RSS_DRIFT_LIMIT_MIB_PER_MIN = 8.0  # after the warm-up; the index itself grows ~1 KiB per insert
REBUILD_ROW_DELAY_S = 0.002
SEARCH_PAUSE_S = 0.0002


@pytest.mark.slow
def test_sixteen_clients_three_minutes_of_mixed_load(tmp_path):
    """bench/load.py on the tiny model, the server with the Docker image's malloc settings: zero errors, the
    RSS when idle again after the load within the bound of the RSS before it."""
    from bench.load import run_load
    from service.process import DEPLOYMENT_MALLOC_ENV

    result = run_load(clients=LOAD_CLIENTS, duration_s=LOAD_DURATION_S, warmup_s=LOAD_WARMUP_S,
                      checkpoint=make_checkpoint(tmp_path / "tiny.pt"), workdir=tmp_path,
                      server_env=DEPLOYMENT_MALLOC_ENV)
    assert result["errors"] == 0, result["error_samples"]
    assert result["server_alive_after"]
    assert result["latency"]["query"]["n"] > 0 and result["latency"]["insert"]["n"] > 0
    rss = {k: v for k, v in result["rss_mib"].items() if k not in ("samples", "split_samples")}
    assert result["rss_mib"]["idle_drift_mib_per_min"] < RSS_DRIFT_LIMIT_MIB_PER_MIN, rss
    p99 = result["latency"]["query"]["p99_ms"]
    print(f"\nload: {result['requests']} requests, 0 errors, query p99 {p99:.0f} ms, RSS idle "
          f"{rss['after_warmup']:.1f} -> {rss['end']:.1f} MiB "
          f"({rss['idle_drift_mib_per_min']:+.2f} MiB/min), max {rss['max']:.0f} MiB")


# ------------------------------------------------------------------------------------------------- the index
def _entry(kid: int, rng: np.random.Generator, dim: int = 8):
    from service.index import Entry

    v = rng.normal(size=dim).astype(np.float32)
    return Entry(kid, v / np.linalg.norm(v), np.zeros(3), float(kid), "s")


def test_index_rebuild_never_shows_an_empty_index_to_a_search():
    """Re-embedding rebuilds a map's index from the store while queries search it (searches run in worker
    threads). Found: the rebuild emptied the index, then read the store and refilled it, so a search in
    between got no hits at all."""
    from service.index import MapIndex

    rng = np.random.default_rng(0)
    entries = [_entry(i, rng) for i in range(1, 51)]
    index = MapIndex(8)
    index.add(entries)

    def slow_store_read():  # the store is read page by page while the rebuild runs
        for e in entries:
            time.sleep(REBUILD_ROW_DELAY_S)
            yield e

    counts: list[int] = []
    stop = threading.Event()

    def searcher() -> None:
        while not stop.is_set():
            counts.append(len(index.search(entries[0].descriptor, 10)))
            time.sleep(SEARCH_PAUSE_S)  # let the rebuilding thread have the GIL

    t = threading.Thread(target=searcher)
    t.start()
    index.replace_all(slow_store_read())
    stop.set()
    t.join()
    assert len(counts) > 0 and min(counts) == 10, f"a search saw {min(counts)} hits during the rebuild"
    assert len(index) == len(entries)


def test_index_add_of_a_present_keyframe_is_a_no_op():
    """Found by reasoning about the same rebuild: an insert commits to the store, the rebuild reads the store
    (with the new row), then the insert adds its entry to the index: the keyframe was in it twice and came
    back twice in one answer. Adding an id that is present must change nothing."""
    from service.index import MapIndex

    rng = np.random.default_rng(1)
    entries = [_entry(i, rng) for i in range(1, 6)]
    index = MapIndex(8)
    index.replace_all(entries)
    index.add([entries[-1]])
    assert len(index) == len(entries)
    hits = index.search(entries[-1].descriptor, 10)
    assert sorted(k for k, _ in hits) == [1, 2, 3, 4, 5]
    index.remove([5])
    assert [k for k, _ in index.search(entries[-1].descriptor, 10)].count(5) == 0
