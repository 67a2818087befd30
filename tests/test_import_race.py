"""A snapshot import (or a plain create) racing an admin's delete of the same new map, at exact interleavings.

The delete can find the new map as soon as the creating transaction commits. The store here is the real
SQLite store and the indexes are real FAISS; a test-only subclass of the store sends the admin's DELETE (over
HTTP, through the same app, from the creating request's worker thread, so it runs to completion there) at one
point of the creating request: right after its transaction commits, or right after the store has returned the
new map. Before the fix the first answered 500 (the read-back after the commit found nothing) and the second
answered 201 for a deleted map and left its FAISS index and its metric behind. The loser must get 404
``map_not_found``, nothing of the map may remain, and the name must be free for the next import.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import pytest
from fastapi.testclient import TestClient

import service.store.sqlite as sqlite_store
from service.app import create_app
from service.config import Settings
from tests.service_util import TINY_GEOMETRY, make_checkpoint, meta_form, pose_at, scan_files, synthetic_scan

COMMIT = "after_commit"  # the creating transaction has committed, create_map has not returned
CREATED = "after_create"  # create_map has returned the new map, the request has not indexed it yet
SOURCE = "town"
TARGET = "copy"
SOURCE_KEYFRAMES = 3
ARCHIVE = {"content-type": "application/gzip"}


class _AfterCommit(sqlite_store._Transaction):
    """The store's transaction, then ``after()`` once it has committed and released the lock."""

    def __init__(self, db: Any, lock: Any, after: Callable[[], None]) -> None:
        super().__init__(db, lock)
        self._after = after

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        super().__exit__(exc_type, exc, tb)
        if exc_type is None:
            self._after()


class RacingStore(sqlite_store.SqliteMapStore):
    """The real store with one armed hook: ``race`` runs once, in the thread of create_map, at ``point``."""

    point = ""
    race: Callable[[], None] | None = None
    _creator: int | None = None

    def _fire(self, point: str) -> None:
        if self.point == point and self.race is not None:
            race, self.race = self.race, None
            race()

    def _tx(self) -> sqlite_store._Transaction:
        if threading.get_ident() != self._creator:
            return super()._tx()
        return _AfterCommit(self._db, self._lock, lambda: self._fire(COMMIT))

    def create_map(self, *args: Any, **kwargs: Any) -> Any:
        self._creator = threading.get_ident()
        try:
            record = super().create_map(*args, **kwargs)
        finally:
            self._creator = None
        self._fire(CREATED)
        return record


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


@pytest.fixture
def client(tmp_path, checkpoint, monkeypatch):
    monkeypatch.setattr(sqlite_store, "SqliteMapStore", RacingStore)  # what load_state opens
    settings = Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=False)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        assert isinstance(c.app.state.service.store, RacingStore)
        yield c


def _snapshot(client: TestClient) -> bytes:
    assert client.post("/v1/maps", json={"name": SOURCE, "geometry": TINY_GEOMETRY}).status_code == 201
    for seed in range(SOURCE_KEYFRAMES):
        r = client.post(f"/v1/maps/{SOURCE}/keyframes", files=scan_files(synthetic_scan(seed)),
                        data=meta_form(pose=pose_at(float(seed), 0.0)))
        assert r.status_code == 201, r.text
    archive = client.get(f"/v1/maps/{SOURCE}/snapshot")
    assert archive.status_code == 200
    return archive.content


def _import(client: TestClient, archive: bytes) -> Any:
    return client.post("/v1/maps/import", params={"name": TARGET}, content=archive, headers=ARCHIVE)


def _create(client: TestClient, _: bytes) -> Any:
    return client.post("/v1/maps", json={"name": TARGET, "geometry": TINY_GEOMETRY})


def _arm_delete(client: TestClient, point: str) -> list[int]:
    """Arm the store so that the admin's DELETE of the target runs at ``point``; returns its status list."""
    statuses: list[int] = []
    store: RacingStore = client.app.state.service.store
    store.point = point
    store.race = lambda: statuses.append(client.delete(f"/v1/maps/{TARGET}").status_code)
    return statuses


def _assert_nothing_left(client: TestClient, source_id: int) -> None:
    state = client.app.state.service
    assert client.get(f"/v1/maps/{TARGET}").status_code == 404
    assert state.store.get_map(TARGET) is None
    assert set(state.indexes.total()) == {source_id}, "a FAISS index outlived its map"
    assert state.metrics.registry.get_sample_value("cctnet_map_keyframes", {"map": TARGET}) is None
    rows = state.store._all("SELECT COUNT(*) FROM keyframes WHERE map_id <> ?", (source_id,))
    assert rows[0][0] == 0, "keyframes of the deleted map are left in the store"


@pytest.mark.parametrize("point", [COMMIT, CREATED])
@pytest.mark.parametrize("request_fn", [_import, _create], ids=["import", "create"])
def test_delete_of_the_new_map_wins_and_the_creator_gets_404(client, point, request_fn):
    archive = _snapshot(client)
    source_id = client.app.state.service.store.get_map(SOURCE).id
    deletes = _arm_delete(client, point)

    r = request_fn(client, archive)

    assert deletes == [204], "the race did not run at the armed point"
    assert r.status_code == 404, r.text
    assert r.json()["code"] == "map_not_found"
    _assert_nothing_left(client, source_id)
    # nothing half-imported holds the name: the same request, unraced, makes a whole map
    again = request_fn(client, archive)
    assert again.status_code == 201, again.text
    want = SOURCE_KEYFRAMES if request_fn is _import else 0
    assert again.json()["stats"]["keyframes"] == want
    state = client.app.state.service
    assert len(state.indexes.get(state.store.get_map(TARGET).id)) == want


def test_delete_after_the_import_answered_deletes_it_whole(client):
    archive = _snapshot(client)
    source_id = client.app.state.service.store.get_map(SOURCE).id
    r = _import(client, archive)
    assert r.status_code == 201 and r.json()["stats"]["keyframes"] == SOURCE_KEYFRAMES
    assert client.delete(f"/v1/maps/{TARGET}").status_code == 204
    _assert_nothing_left(client, source_id)
