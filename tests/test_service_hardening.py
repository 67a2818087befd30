"""In-process tests of the hardening: the one row validator (API and import alike), unknown fields, the
row limits from settings, the request guard (auth and body limits before the body, quotas), the last
admin key, private store files and import off the event loop. The real-server cases (raw sockets, slow
clients, disconnects) are in tests/test_hostile_input.py."""

from __future__ import annotations

import base64
import io
import json
import stat
import tarfile
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.formats import write_npy
from service import codec
from service.app import create_app
from service.auth import generate_key, hash_key
from service.config import Settings
from service.quotas import RequestQuotas
from service.store.sqlite import SqliteMapStore
from service.validation import (
    InvalidRow,
    RowLimits,
    check_descriptor,
    check_pose,
    check_range_image,
    check_row,
)
from tests.service_util import (
    TINY_GEOMETRY,
    TINY_SPEC,
    make_checkpoint,
    meta_form,
    pose_at,
    scan_files,
    synthetic_scan,
)

LIMITS = RowLimits(max_tags=3, max_id_length=10, max_metadata_bytes=100)
WAIT_S = 30.0


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


def _err(r, status, code):
    assert r.status_code == status, r.text
    body = r.json()
    assert body["code"] == code, body
    assert body["detail"]
    return body["detail"]


@pytest.fixture
def client(tmp_path, checkpoint):
    settings = Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=False,
                        max_tags=LIMITS.max_tags, max_id_length=LIMITS.max_id_length,
                        max_metadata_bytes=LIMITS.max_metadata_bytes, max_body_bytes=200_000)
    with TestClient(create_app(settings)) as c:
        assert c.post("/v1/maps", json={"name": "town", "geometry": TINY_GEOMETRY}).status_code == 201
        yield c


def _add(client, **meta):
    meta.setdefault("pose", pose_at(0.0, 0.0))
    return client.post("/v1/maps/town/keyframes", files=scan_files(synthetic_scan(1)), data=meta_form(**meta))


# ------------------------------------------------------------------------------------------------ validator
def _row(**kw):
    row = {"pose": np.eye(4), "timestamp": 1.0, "robot_id": "r", "session_id": "s", "tags": ["a"],
           "metadata": {"k": 1}, "limits": LIMITS}
    row.update(kw)
    return row


@pytest.mark.parametrize("change, field", [
    ({"timestamp": float("nan")}, "timestamp"),
    ({"timestamp": "1.0"}, "timestamp"),
    ({"pose": np.diag([2.0, 1.0, 1.0, 1.0])}, "pose"),
    ({"pose": np.diag([-1.0, 1.0, 1.0, 1.0])}, "pose"),
    ({"pose": np.full((4, 4), np.inf)}, "pose"),
    ({"robot_id": "x" * 11}, "robot_id"),
    ({"session_id": 5}, "session_id"),
    ({"tags": ["a"] * 4}, "tags"),
    ({"tags": ["a", "y" * 11]}, "tags.1"),
    ({"metadata": {"a": float("nan")}}, "metadata"),
    ({"metadata": {"a": "z" * 100}}, "metadata"),
    ({"metadata": [1, 2]}, "metadata"),
])
def test_check_row_refuses_each_broken_field(change, field):
    check_row(**_row())
    with pytest.raises(InvalidRow) as info:
        check_row(**_row(**change))
    assert info.value.field == field


def test_descriptor_pose_and_range_image_rules():
    unit = np.ones(32, np.float32) / np.sqrt(32)
    check_descriptor(unit, 32)
    for bad, dim in ((unit * 2, 32), (unit, 16), (np.full(32, np.nan), None)):
        with pytest.raises(InvalidRow):
            check_descriptor(bad, dim)
    rot = np.eye(4)
    rot[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
    check_pose(rot.reshape(-1).tolist())
    img = np.full(TINY_SPEC.shape, 10.0, np.float32)
    check_range_image(img, TINY_SPEC.shape, TINY_SPEC.max_range)
    img[0, 0] = 1e30
    with pytest.raises(InvalidRow, match="max_range"):
        check_range_image(img, TINY_SPEC.shape, TINY_SPEC.max_range)


# ------------------------------------------------------------------------------------------------ API
def test_unknown_fields_are_422_naming_them(client):
    r = client.post("/v1/maps/town/query", files=scan_files(synthetic_scan(1)),
                    data=meta_form(session_id="s", timestamp=1.0, filters={"exclude_sesion_within_s": 5}))
    assert "exclude_sesion_within_s" in _err(r, 422, "validation_error")
    r = client.post("/v1/maps", json={"name": "x", "geometry": TINY_GEOMETRY, "index": "hnsw"})
    assert "index" in _err(r, 422, "validation_error")
    assert "colour" in _err(_add(client, colour="red"), 422, "validation_error")


def test_row_limits_come_from_the_settings(client):
    assert _add(client, tags=["a", "b", "c"], robot_id="r" * 10, metadata={"n": 1}).status_code == 201
    assert "tags" in _err(_add(client, tags=["a"] * 4), 422, "validation_error")
    assert "robot_id" in _err(_add(client, robot_id="r" * 11), 422, "validation_error")
    assert "metadata" in _err(_add(client, metadata={"a": "z" * 100}), 422, "validation_error")
    r = client.post("/v1/maps/town/query", files=scan_files(synthetic_scan(1)),
                    data=meta_form(session_id="q" * 11))
    assert "session_id" in _err(r, 422, "validation_error")
    entries = [{"pose": pose_at(0, 0)}, {"pose": pose_at(1, 0), "metadata": {"a": "z" * 100}}]
    files = [("scan", (f"{i}.bin", synthetic_scan(i).tobytes())) for i in (1, 2)]
    r = client.post("/v1/maps/town/keyframes/batch", files=files, data=meta_form(keyframes=entries))
    assert "keyframes.1" in _err(r, 422, "validation_error")
    assert client.get("/v1/maps/town").json()["stats"]["keyframes"] == 1  # only the first insert


def test_range_image_beyond_the_sensor_is_refused(client):
    img = np.full(TINY_SPEC.shape, 10.0, np.float32)
    ok = client.post("/v1/maps/town/keyframes", content=write_npy(img),
                     headers={"Content-Type": "application/x-npy"},
                     params={"meta": json.dumps({"pose": pose_at(0, 0)})})
    assert ok.status_code == 201, ok.text
    img[3, 5] = 1e30
    r = client.post("/v1/maps/town/keyframes", content=write_npy(img),
                    headers={"Content-Type": "application/x-npy"},
                    params={"meta": json.dumps({"pose": pose_at(0, 0)})})
    _err(r, 422, "range_out_of_bounds")
    geometry = {**TINY_GEOMETRY, "max_range": 1e6}
    _err(client.post("/v1/maps", json={"name": "far", "geometry": geometry}), 422, "validation_error")


# ------------------------------------------------------------------------------------------------ import
def _tar(manifest: dict, rows: list[dict]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in (("manifest.json", json.dumps(manifest).encode()),
                           ("keyframes.jsonl", "".join(json.dumps(r) + "\n" for r in rows).encode())):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def _snapshot(client) -> tuple[dict, dict]:
    assert _add(client).status_code == 201
    archive = client.get("/v1/maps/town/snapshot").content
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        manifest = json.loads(tar.extractfile("manifest.json").read())
        (row,) = [json.loads(x) for x in tar.extractfile("keyframes.jsonl").read().splitlines()]
    return manifest, row


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def test_import_refuses_every_row_the_api_would_refuse(client):
    manifest, row = _snapshot(client)
    pose = np.asarray(row["pose"])
    descriptor = np.frombuffer(base64.b64decode(row["descriptor"]), "<f4")
    image = codec.decode_range_image(base64.b64decode(row["range_image"]))
    far = image.copy()
    far[0, 0] = 1e30  # the codec clips to 655.34 m, still past the sensor's 60 m
    bad_rows = {
        "NaN timestamp": {**row, "timestamp": float("nan")},
        "timestamp as text": {**row, "timestamp": "soon"},
        "not a rotation": {**row, "pose": (pose * 2).tolist()},
        "too many tags": {**row, "tags": ["t"] * 1000},
        "robot id too long": {**row, "robot_id": "r" * 100_000},
        "robot id not a string": {**row, "robot_id": None},
        "NaN metadata": {**row, "metadata": {"a": float("nan")}},
        "metadata too large": {**row, "metadata": {"a": "z" * 1000}},
        "descriptor not unit": {**row, "descriptor": _b64((descriptor * 3).astype("<f4").tobytes())},
        "descriptor of another size": {**row, "descriptor": _b64(descriptor[:-1].astype("<f4").tobytes())},
        "range beyond the sensor": {**row, "range_image": _b64(codec.encode_range_image(far))},
        "unknown field": {**row, "extra": 1},
        "another model's row": {**row, "model_checksum": "f" * 64},
    }
    for name, bad in bad_rows.items():
        r = client.post("/v1/maps/import", params={"name": "imp"}, content=_tar(manifest, [bad]))
        assert r.status_code == 400, (name, r.status_code, r.text)
        assert r.json()["code"] == "bad_snapshot", (name, r.text)
    bad_maps = {
        "description too long": {"description": "d" * 1_000_000},
        "infinite range": {"geometry": {**manifest["map"]["geometry"], "max_range": 1e30}},
        "unknown geometry field": {"geometry": {**manifest["map"]["geometry"], "colour": "red"}},
    }
    for name, change in bad_maps.items():
        bad_manifest = {**manifest, "map": {**manifest["map"], **change}}
        r = client.post("/v1/maps/import", params={"name": "imp"}, content=_tar(bad_manifest, [row]))
        assert r.status_code == 400, (name, r.status_code, r.text)
    assert [m["name"] for m in client.get("/v1/maps").json()["items"]] == ["town"]
    r = client.post("/v1/maps/import", params={"name": "imp"}, content=_tar(manifest, [row]))
    assert r.status_code == 201, r.text  # the untouched row imports


def test_import_validates_off_the_event_loop(client, monkeypatch):
    """While an import's archive is being read, the server still answers: the reading blocks its thread
    until /healthz has been answered, which cannot happen if it blocked the event loop instead."""
    import service.snapshot as snapshot

    _snapshot(client)
    archive = client.get("/v1/maps/town/snapshot").content
    entered, answered = threading.Event(), threading.Event()
    seen = {}
    real = snapshot.read_members

    def blocking_read(*args):
        entered.set()
        seen["answered"] = answered.wait(WAIT_S)
        return real(*args)

    monkeypatch.setattr(snapshot, "read_members", blocking_read)
    out = []
    worker = threading.Thread(target=lambda: out.append(
        client.post("/v1/maps/import", params={"name": "copy"}, content=archive)))
    worker.start()
    assert entered.wait(WAIT_S)
    assert client.get("/healthz").status_code == 200
    answered.set()
    worker.join(WAIT_S)
    assert seen["answered"] is True
    assert out[0].status_code == 201, out[0].text


# ------------------------------------------------------------------------------------------------ guard
@pytest.fixture
def keyed(tmp_path, checkpoint):
    def make(**kw):
        settings = Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=True,
                            max_body_bytes=50_000, **kw)
        store = SqliteMapStore(settings.db_path)
        keys = {}
        for role in ("read", "write", "admin"):
            keys[role] = generate_key()
            store.add_api_key(f"{role}-key", role, hash_key(keys[role]))
        store.close()
        return TestClient(create_app(settings)), keys

    return make


def test_key_and_body_limit_come_before_the_body_is_parsed(keyed):
    client, keys = keyed()
    with client:
        for path in ("/v1/maps", "/v1/keys"):
            bad_json = {"content": b"{not json", "headers": {"Content-Type": "application/json"}}
            _err(client.post(path, **bad_json), 401, "missing_api_key")
            _err(client.post(path, headers={**bad_json["headers"], "X-API-Key": "cct_nope"},
                             content=bad_json["content"]), 401, "invalid_api_key")
            _err(client.post(path, headers={**bad_json["headers"], "X-API-Key": keys["read"]},
                             content=bad_json["content"]), 403, "forbidden")
            big = json.dumps({"name": "x", "description": "d" * 60_000}).encode()
            _err(client.post(path, content=big, headers={"Content-Type": "application/json",
                                                         "X-API-Key": keys["admin"]}), 413, "body_too_large")

        def chunks():  # no Content-Length: counted as it streams
            for _ in range(10):
                yield b" " * 10_000

        r = client.post("/v1/maps", content=chunks(), headers={"Content-Type": "application/json",
                                                               "X-API-Key": keys["admin"]})
        _err(r, 413, "body_too_large")
        _err(client.post("/v1/maps", content=b"{}", headers={"Content-Length": "ten",
                                                            "X-API-Key": keys["admin"]}),
             400, "bad_content_length")
        r = client.post("/v1/maps", json={"name": "ok", "geometry": TINY_GEOMETRY},
                        headers={"X-API-Key": keys["write"]})
        assert r.status_code == 201, r.text


def test_quota_per_key_answers_429_with_retry_after(keyed):
    client, keys = keyed(quota_per_s=0.001, quota_burst=2)
    with client:
        for _ in range(2):
            assert client.get("/v1/maps", headers={"X-API-Key": keys["read"]}).status_code == 200
        r = client.get("/v1/maps", headers={"X-API-Key": keys["read"]})
        _err(r, 429, "quota_exceeded")
        assert int(r.headers["Retry-After"]) >= 1
        assert client.get("/v1/maps", headers={"X-API-Key": keys["write"]}).status_code == 200  # per key
        assert client.get("/healthz").status_code == 200  # open routes have no quota


def test_token_bucket_refills_at_its_rate():
    now = [0.0]
    quotas = RequestQuotas(rate=2.0, burst=3, clock=lambda: now[0])
    assert [quotas.take("k") for _ in range(4)] == [0, 0, 0, 1]
    now[0] = 0.5  # one token back
    assert quotas.take("k") == 0 and quotas.take("k") == 1
    assert quotas.take("other") == 0
    assert RequestQuotas(rate=0.0, burst=1).take("k") == 0  # off


def test_the_last_admin_key_cannot_be_deleted(keyed):
    client, keys = keyed()
    with client:
        admin = {"X-API-Key": keys["admin"]}
        listed = client.get("/v1/keys", headers=admin).json()["items"]
        (admin_id,) = [k["id"] for k in listed if k["role"] == "admin"]
        _err(client.delete(f"/v1/keys/{admin_id}", headers=admin), 409, "last_admin_key")
        second = client.post("/v1/keys", json={"name": "second", "role": "admin"}, headers=admin).json()
        assert client.delete(f"/v1/keys/{admin_id}", headers=admin).status_code == 204
        other = {"X-API-Key": second["key"]}
        _err(client.delete(f"/v1/keys/{second['id']}", headers=other), 409, "last_admin_key")
        assert client.get("/v1/keys", headers=other).status_code == 200


def test_store_files_and_folders_are_private(tmp_path):
    path = tmp_path / "new" / "deeper" / "cctnet.sqlite3"
    store = SqliteMapStore(path)
    store.add_api_key("k", "admin", "h" * 64)
    files = [p for p in path.parent.iterdir()]
    assert {p.name for p in files} >= {"cctnet.sqlite3", "cctnet.sqlite3-wal", "cctnet.sqlite3-shm"}
    for p in files:
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    for folder in (path.parent, path.parent.parent):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700, folder
    store.close()
    path.chmod(0o644)
    SqliteMapStore(path).close()  # an existing store is held to 0600 when opened
    assert stat.S_IMODE(path.stat().st_mode) == 0o600


def test_a_route_that_declares_no_role_stops_the_guard(tmp_path, checkpoint):
    """The guard learns each route's role from its dependency; a keyed-looking route without one (not in
    OPEN_OPERATIONS) is a mistake it refuses to guess about."""
    app = create_app(Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=True))

    @app.get("/v1/forgotten", operation_id="forgotten")
    async def forgotten() -> dict:
        return {}

    with TestClient(app) as client, pytest.raises(RuntimeError, match="forgotten"):
        client.get("/v1/forgotten")
