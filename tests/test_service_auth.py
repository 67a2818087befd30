"""API keys: hashed at rest, roles read < write < admin, health open, auth off only on loopback."""

import sqlite3

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from service.app import create_app
from service.auth import hash_key
from service.cli import app as cli
from service.config import Settings
from tests.service_util import TINY_GEOMETRY, make_checkpoint, meta_form, pose_at, scan_files, synthetic_scan


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


@pytest.fixture
def setup(tmp_path, checkpoint):
    result = CliRunner().invoke(cli, ["create-key", "--role", "admin", "--name", "root",
                                      "--data-dir", str(tmp_path / "data")])
    assert result.exit_code == 0, result.output
    admin = result.output.strip()
    settings = Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=True)
    with TestClient(create_app(settings)) as c:
        keys = {"admin": admin}
        for role in ("read", "write"):
            r = c.post("/v1/keys", json={"name": role, "role": role}, headers={"X-API-Key": admin})
            assert r.status_code == 201, r.text
            keys[role] = r.json()["key"]
        yield c, keys, settings


def _h(key):
    return {"X-API-Key": key}


def test_keys_are_hashed_at_rest(setup):
    client, keys, settings = setup
    db = sqlite3.connect(settings.db_path)
    stored = [row[0] for row in db.execute("SELECT key_hash FROM api_keys")]
    raw = db.execute("SELECT * FROM api_keys").fetchall()
    db.close()
    assert sorted(stored) == sorted(hash_key(k) for k in keys.values())
    assert not any(k in str(raw) for k in keys.values())
    listed = client.get("/v1/keys", headers=_h(keys["admin"])).json()["items"]
    assert {k["role"] for k in listed} == {"read", "write", "admin"} and all("key" not in k for k in listed)


def test_health_is_open_everything_else_needs_a_key(setup):
    client, keys, _ = setup
    assert client.get("/healthz").status_code == 200
    assert client.get("/readyz").status_code == 200
    for path in ("/v1/model", "/v1/maps", "/metrics"):
        r = client.get(path)
        assert (r.status_code, r.json()["code"]) == (401, "missing_api_key")
        r = client.get(path, headers=_h("cct_wrong"))
        assert (r.status_code, r.json()["code"]) == (401, "invalid_api_key")
        assert client.get(path, headers=_h(keys["read"])).status_code == 200


def test_roles(setup):
    client, keys, _ = setup
    body = {"name": "town", "geometry": TINY_GEOMETRY}
    r = client.post("/v1/maps", json=body, headers=_h(keys["read"]))
    assert (r.status_code, r.json()["code"]) == (403, "forbidden")
    assert client.post("/v1/maps", json=body, headers=_h(keys["write"])).status_code == 201
    add = {"files": scan_files(synthetic_scan(1)), "data": meta_form(pose=pose_at(0, 0))}
    assert client.post("/v1/maps/town/keyframes", headers=_h(keys["read"]), **add).status_code == 403
    assert client.post("/v1/maps/town/keyframes", headers=_h(keys["write"]), **add).status_code == 201
    q = {"files": scan_files(synthetic_scan(1)), "data": meta_form(k=1)}
    assert client.post("/v1/maps/town/query", headers=_h(keys["read"]), **q).status_code == 200
    assert client.post("/v1/maps/town/localize", headers=_h(keys["read"]), **add).status_code == 403
    assert client.get("/v1/maps/town/snapshot", headers=_h(keys["read"])).status_code == 200
    for method, path in (("DELETE", "/v1/maps/town"), ("POST", "/v1/maps/town/reembed"),
                         ("POST", "/v1/maps/import"), ("GET", "/v1/keys"), ("POST", "/v1/keys")):
        r = client.request(method, path, headers=_h(keys["write"]))
        assert (r.status_code, r.json()["code"]) == (403, "forbidden"), path
    assert client.post("/v1/maps/town/reembed", headers=_h(keys["admin"])).status_code == 200
    victim = client.get("/v1/keys", headers=_h(keys["admin"])).json()["items"][1]
    assert client.delete(f"/v1/keys/{victim['id']}", headers=_h(keys["admin"])).status_code == 204
    r = client.get("/v1/maps", headers=_h(keys[victim["name"]]))
    assert (r.status_code, r.json()["code"]) == (401, "invalid_api_key")
    assert client.delete("/v1/keys/999", headers=_h(keys["admin"])).json()["code"] == "api_key_not_found"
    assert client.delete("/v1/maps/town", headers=_h(keys["admin"])).status_code == 204


def test_auth_off_only_on_loopback(tmp_path, checkpoint):
    with pytest.raises(ValueError, match="loopback"):
        create_app(Settings(host="0.0.0.0", auth_enabled=False, data_dir=tmp_path, model_path=checkpoint))
    with TestClient(create_app(Settings(auth_enabled=False, data_dir=tmp_path, model_path=checkpoint))) as c:
        assert c.get("/v1/maps").status_code == 200


def test_serve_refuses_missing_model_and_open_public_bind(tmp_path):
    r = CliRunner().invoke(cli, ["serve", "--model", str(tmp_path / "none.pt")])
    assert r.exit_code == 2 and "model checkpoint not found" in r.output and "Traceback" not in r.output
    ck = make_checkpoint(tmp_path / "m.pt")
    r = CliRunner().invoke(cli, ["serve", "--model", str(ck), "--host", "0.0.0.0", "--no-auth"])
    assert r.exit_code == 2 and "loopback" in r.output
