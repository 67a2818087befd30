"""Auth on every route: the app's routes are enumerated, so a new route that forgets its key check fails here.

The expected role of each operation is written out by hand below (not read from the code), and the set of
operation ids must match the app's exactly: adding a route means deciding, here, who may call it.
"""

import re

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import generate_key, hash_key
from service.config import Settings
from service.store.sqlite import SqliteMapStore
from tests.service_util import TINY_GEOMETRY, make_checkpoint, meta_form, pose_at, scan_files, synthetic_scan

ROLES = ("read", "write", "admin")
OPEN = None
# operation id -> the least role that may call it (OPEN: no key needed).
REQUIRED_ROLE = {
    "health": OPEN, "ready": OPEN,
    "metrics": "read", "get_model": "read",
    "create_api_key": "admin", "list_api_keys": "admin", "delete_api_key": "admin",
    "create_map": "write", "list_maps": "read", "get_map": "read", "delete_map": "admin",
    "reembed_map": "admin",
    "add_keyframe": "write", "add_keyframes": "write", "list_keyframes": "read", "get_keyframe": "read",
    "delete_keyframe": "write", "get_range_image": "read", "list_closures": "read",
    "query_map": "read", "localize": "write", "describe_scan": "read",
    "snapshot_map": "read", "import_map": "admin",
}
# FastAPI's own documentation routes: the contract is public (it is committed to the repository).
DOC_PATHS = {"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc"}
# The map viewer's static files (service/viewer.py): a page anyone may load; its API calls carry the key.
VIEWER_PATHS = {"/ui"}
# Path parameters filled with values that exist nowhere: an authorised call then ends in 404/422, never
# in a write, so the sweep cannot change the store under the later checks.
PATH_VALUES = {"map_name": "no-such-map", "keyframe_id": "987654", "key_id": "987654"}
AUTH_CODES = {401, 403}


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    root = tmp_path_factory.mktemp("auth_routes")
    checkpoint = make_checkpoint(root / "tiny.pt")
    settings = Settings(data_dir=root / "data", model_path=checkpoint, auth_enabled=True)
    store = SqliteMapStore(settings.db_path)
    keys = {}
    for role in ROLES:
        keys[role] = generate_key()
        store.add_api_key(f"{role}-key", role, hash_key(keys[role]))
    store.close()
    app = create_app(settings)
    with TestClient(app) as client:
        yield app, client, keys


def _h(key):
    return {"X-API-Key": key}


def _route_table(app):
    """(path, methods, route) of every route, routers included (FastAPI >= 0.16x nests them lazily)."""
    try:
        from fastapi.routing import iter_route_contexts
    except ImportError:  # older FastAPI: included routes are flattened into app.routes
        return [(r.path, r.methods, r) for r in app.routes]
    return [(c.path, c.methods, c.route) for c in iter_route_contexts(app.routes)]


def _routes(app):
    for path, methods, route in _route_table(app):
        if isinstance(route, APIRoute):
            for method in sorted(methods):
                yield path, route.operation_id, method


def _url(path):
    return re.sub(r"\{(\w+)\}", lambda m: PATH_VALUES[m.group(1)], path)


def test_every_route_is_classified(keyed):
    app, _, _ = keyed
    table = _route_table(app)
    ops = [route.operation_id for _, _, route in table if isinstance(route, APIRoute)]
    assert len(ops) == len(set(ops)) and set(ops) == set(REQUIRED_ROLE)
    other = {path for path, _, route in table if not isinstance(route, APIRoute)}
    assert other <= DOC_PATHS | VIEWER_PATHS, \
        f"non-API routes outside the documentation and the viewer: {other - DOC_PATHS - VIEWER_PATHS}"


def test_every_route_but_health_needs_a_key_of_the_right_role(keyed):
    app, client, keys = keyed
    checked = 0
    for path, op, method in _routes(app):
        need = REQUIRED_ROLE[op]
        url = _url(path)
        if need is OPEN:
            assert client.request(method, url).status_code == 200, (method, url)
            continue
        r = client.request(method, url)
        assert (r.status_code, r.json()["code"]) == (401, "missing_api_key"), (method, url, r.text)
        r = client.request(method, url, headers=_h("cct_" + "x" * 43))
        assert (r.status_code, r.json()["code"]) == (401, "invalid_api_key"), (method, url, r.text)
        r = client.request(method, url, headers=_h(""))
        assert r.status_code == 401, (method, url, r.text)
        for role in ROLES:
            r = client.request(method, url, headers=_h(keys[role]))
            if ROLES.index(role) < ROLES.index(need):
                assert (r.status_code, r.json()["code"]) == (403, "forbidden"), (method, url, role, r.text)
            else:
                assert r.status_code not in AUTH_CODES, (method, url, role, r.text)
        checked += 1
    assert checked >= len(REQUIRED_ROLE) - 2


def test_key_in_query_string_or_bearer_header_is_not_accepted(keyed):
    _, client, keys = keyed
    assert client.get(f"/v1/maps?api_key={keys['admin']}").status_code == 401
    assert client.get("/v1/maps", headers={"Authorization": f"Bearer {keys['admin']}"}).status_code == 401


def test_read_cannot_write_write_cannot_delete_maps_admin_can(keyed):
    _, client, keys = keyed
    body = {"name": "roles", "geometry": TINY_GEOMETRY}
    assert client.post("/v1/maps", json=body, headers=_h(keys["read"])).status_code == 403
    assert client.post("/v1/maps", json=body, headers=_h(keys["write"])).status_code == 201
    add = {"files": scan_files(synthetic_scan(3)), "data": meta_form(pose=pose_at(1.0, 2.0))}
    assert client.post("/v1/maps/roles/keyframes", headers=_h(keys["read"]), **add).status_code == 403
    r = client.post("/v1/maps/roles/keyframes", headers=_h(keys["write"]), **add)
    assert r.status_code == 201
    kid = r.json()["id"]
    assert client.delete(f"/v1/maps/roles/keyframes/{kid}", headers=_h(keys["read"])).status_code == 403
    stats = client.get("/v1/maps/roles", headers=_h(keys["read"])).json()["stats"]
    assert stats["keyframes"] == 1  # the refused writes wrote nothing

    assert client.delete("/v1/maps/roles", headers=_h(keys["write"])).status_code == 403
    assert client.get("/v1/maps/roles", headers=_h(keys["read"])).status_code == 200
    assert client.delete("/v1/maps/roles", headers=_h(keys["admin"])).status_code == 204
    assert client.get("/v1/maps/roles", headers=_h(keys["read"])).status_code == 404


def test_a_revoked_key_stops_working_at_once(keyed):
    _, client, keys = keyed
    r = client.post("/v1/keys", json={"name": "temp", "role": "write"}, headers=_h(keys["admin"]))
    assert r.status_code == 201
    temp = r.json()
    assert client.get("/v1/maps", headers=_h(temp["key"])).status_code == 200
    assert client.post("/v1/keys", json={"name": "x", "role": "admin"},
                       headers=_h(temp["key"])).status_code == 403  # write cannot mint an admin key
    assert client.delete(f"/v1/keys/{temp['id']}", headers=_h(keys["admin"])).status_code == 204
    r = client.get("/v1/maps", headers=_h(temp["key"]))
    assert (r.status_code, r.json()["code"]) == (401, "invalid_api_key")
