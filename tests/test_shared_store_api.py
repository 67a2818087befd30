"""The API on each store: text a store cannot keep is refused the same way on both (422, nothing written),
and on PostgreSQL two apps sharing the database share its keys (a key made through one works on the other)
and follow each other's writes."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import generate_key, hash_key
from service.config import Settings
from service.store.open import open_store
from tests.pg_util import fresh_database
from tests.service_util import TINY_GEOMETRY, make_checkpoint, meta_form, pose_at, scan_files, synthetic_scan

DEADLINE_S = 15.0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    with fresh_database("api") as url:
        yield url


def _settings(tmp_path, checkpoint, url: str | None) -> Settings:
    if url is not None:  # a clean database for each test
        import psycopg

        open_store(Settings(database_url=url)).close()  # migrated
        with psycopg.connect(url, autocommit=True) as conn:
            conn.execute("TRUNCATE closures, keyframes, maps, api_keys, changes")
            conn.execute("UPDATE feed_state SET pruned_through = 0")
    return Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=False, database_url=url,
                    feed_poll_s=0.2)


@pytest.fixture(params=["sqlite", "postgres"])
def settings(request, tmp_path, checkpoint) -> Settings:
    url = request.getfixturevalue("postgres_url") if request.param == "postgres" else None
    return _settings(tmp_path, checkpoint, url)


def _add(client, robot_id="r1", map_name="town"):
    return client.post(f"/v1/maps/{map_name}/keyframes", files=scan_files(synthetic_scan(3)),
                       data=meta_form(pose=pose_at(0, 0), robot_id=robot_id, session_id="s"))


def test_text_no_store_can_keep_is_refused(settings):
    with TestClient(create_app(settings)) as c:
        r = c.post("/v1/maps", json={"name": "town", "geometry": TINY_GEOMETRY, "description": "a\x00b"})
        assert r.status_code == 422 and "NUL" in r.json()["detail"]
        assert c.post("/v1/maps", json={"name": "town", "geometry": TINY_GEOMETRY}).status_code == 201
        r = _add(c, robot_id="r\x00")
        assert r.status_code == 422 and r.json()["code"] == "validation_error", r.text
        assert "NUL" in r.json()["detail"]
        assert c.get("/v1/maps/town").json()["stats"]["keyframes"] == 0
        assert _add(c).status_code == 201


def test_readiness_fields(settings):
    with TestClient(create_app(settings)) as c:
        body = c.get("/readyz").json()
        assert body["ready"] is True and body["caught_up"] is True
        if settings.database_url is None:
            assert body["feed_sequence"] is None
        else:
            assert isinstance(body["feed_sequence"], int)


def test_two_apps_on_one_database_share_keys_and_writes(postgres_url, checkpoint, tmp_path):
    settings = _settings(tmp_path, checkpoint, postgres_url)
    admin = generate_key()
    store = open_store(settings)
    store.add_api_key("ops", "admin", hash_key(admin))
    store.close()
    on = settings.model_copy(update={"auth_enabled": True})
    with TestClient(create_app(on)) as a, TestClient(create_app(on)) as b:
        r = a.post("/v1/keys", json={"name": "robot", "role": "write"}, headers={"X-API-Key": admin})
        assert r.status_code == 201, r.text
        robot = {"X-API-Key": r.json()["key"]}
        r = b.post("/v1/maps", json={"name": "town", "geometry": TINY_GEOMETRY}, headers=robot)
        assert r.status_code == 201, r.text  # B knows the key A made
        deadline = time.monotonic() + DEADLINE_S
        while a.get("/readyz").json()["maps"] != 1:  # A's follower indexes B's map
            assert time.monotonic() < deadline, "A did not index the map B created"
            time.sleep(0.05)
        kid = b.post("/v1/maps/town/keyframes", files=scan_files(synthetic_scan(3)), headers=robot,
                     data=meta_form(pose=pose_at(0, 0), session_id="s")).json()["id"]
        query = {"files": scan_files(synthetic_scan(3)), "headers": robot,
                 "data": meta_form(k=1, rerank=False, min_separation_m=0.0)}
        while not (hits := a.post("/v1/maps/town/query", **query).json()["hits"]):
            assert time.monotonic() < deadline, "A did not index the keyframe B added"
            time.sleep(0.05)
        assert hits[0]["keyframe_id"] == kid
        key_id = next(k["id"] for k in a.get("/v1/keys", headers={"X-API-Key": admin}).json()["items"]
                      if k["name"] == "robot")
        assert a.delete(f"/v1/keys/{key_id}", headers={"X-API-Key": admin}).status_code == 204
        assert b.get("/v1/maps", headers=robot).status_code == 401  # revoked on A: refused by B at once


def test_a_follower_behind_the_pruned_log_rebuilds_from_the_store(postgres_url, checkpoint, tmp_path):
    """A replica that missed changes the log no longer holds (it was away longer than the retention) finds
    out from ``pruned_through`` and rebuilds every index from the store: a deleted keyframe and a deleted
    map are gone from it, a new map is there."""
    import numpy as np

    from service.app import close_state, load_state
    from service.metrics import Metrics
    from service.state import ServiceState
    from service.store.base import NewKeyframe

    settings = _settings(tmp_path, checkpoint, postgres_url)
    state = ServiceState(settings=settings, metrics=Metrics())
    load_state(state)
    other = open_store(settings)  # another replica's writes
    try:
        gone = other.create_map("gone", TINY_GEOMETRY, "flat", "", True, state.model.checksum)
        state.follower.catch_up()
        assert state.indexes.get(gone.id) is not None
        state.follower.stop()  # away from here on
        dim = int(state.model.config.descriptor_dim)
        frame = NewKeyframe(pose=np.eye(4), timestamp=0.0, robot_id="", session_id="s", tags=[], metadata={},
                            descriptor=np.full(dim, dim ** -0.5, np.float32), column_features=b"",
                            range_image=None, model_checksum=state.model.checksum)
        town = other.create_map("town", TINY_GEOMETRY, "flat", "", True, state.model.checksum)
        kept, deleted = other.add_keyframes(town.id, [frame, frame])
        other.delete_keyframe(town.id, deleted.id)
        other.delete_map(gone.id)
        feed = other.open_change_feed()
        assert feed.prune(time.time() + 1) > 0  # all of it
        feed.close()
        assert state.follower.catch_up() == 0 and state.follower.rebuilds == 1
        assert state.indexes.get(gone.id) is None
        assert len(state.indexes.get(town.id)) == 1
        assert [i for i, _ in state.indexes.get(town.id).search(frame.descriptor, 5)] == [kept.id]
        assert state.follower.catch_up() == 0 and state.follower.rebuilds == 1  # once
    finally:
        other.close()
        close_state(state)


def test_a_database_url_that_is_not_postgresql_is_refused():
    for url in ("mysql://db/cctnet", "sqlite:///x.db", "127.0.0.1:5432"):
        with pytest.raises(ValueError, match="CCTNET_DATABASE_URL"):
            Settings(database_url=url).check()
    with pytest.raises(ValueError, match="POOL_MIN"):
        Settings(database_url="postgresql://db/x", database_pool_min=9, database_pool_max=2).check()
    Settings(database_url="postgres://u@db:5432/x").check()


def test_a_replica_cut_off_from_the_database_turns_unready_and_recovers(postgres_url, checkpoint, tmp_path):
    import psycopg
    from psycopg import sql

    from tests.pg_util import ADMIN_URL

    name = postgres_url.rpartition("/")[2]
    settings = _settings(tmp_path, checkpoint, postgres_url).model_copy(
        update={"feed_stale_s": 1.0, "database_connect_timeout_s": 2.0})

    def allow(on: bool) -> None:
        with psycopg.connect(ADMIN_URL, autocommit=True) as admin:
            admin.execute(sql.SQL("ALTER DATABASE {} ALLOW_CONNECTIONS {}").format(
                sql.Identifier(name), sql.SQL("true" if on else "false")))
            if not on:
                admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s",
                              (name,))

    def wait_for(status: int) -> dict:
        deadline = time.monotonic() + DEADLINE_S
        while (r := c.get("/readyz")).status_code != status:
            assert time.monotonic() < deadline, f"/readyz stayed {r.status_code}: {r.json()}"
            time.sleep(0.1)
        return r.json()

    with TestClient(create_app(settings)) as c:
        assert c.get("/readyz").status_code == 200
        try:
            allow(False)
            body = wait_for(503)
            assert body["ready"] is False and body["caught_up"] is False
        finally:
            allow(True)
        body = wait_for(200)
        assert body["caught_up"] is True
        assert c.post("/v1/maps", json={"name": "back", "geometry": TINY_GEOMETRY}).status_code == 201
