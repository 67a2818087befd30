"""Loop closures recorded by localize (add=true), GET /v1/maps/{map}/closures, a keyframe's range image as
PNG, and the viewer's static page behind the request guard: the real app (TestClient with its lifespan) on a
real SQLite store, keys made by the CLI."""

import io

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image
from typer.testing import CliRunner

from service.app import create_app
from service.cli import app as cli
from service.config import Settings
from service.png import grey_png, range_image_png
from service.store.base import NewClosure, NewKeyframe
from service.store.sqlite import SqliteMapStore
from tests.service_util import (
    TINY_GEOMETRY,
    TINY_SPEC,
    make_checkpoint,
    meta_form,
    pose_at,
    scan_files,
    synthetic_scan,
)

PLACES = 4


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


@pytest.fixture
def setup(tmp_path, checkpoint):
    """(client, {role: key}): an app with auth on, an admin key from the CLI, read and write keys."""
    result = CliRunner().invoke(cli, ["create-key", "--role", "admin", "--name", "root",
                                      "--data-dir", str(tmp_path / "data")])
    assert result.exit_code == 0, result.output
    keys = {"admin": result.output.strip()}
    settings = Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=True)
    with TestClient(create_app(settings)) as c:
        for role in ("read", "write"):
            r = c.post("/v1/keys", json={"name": role, "role": role}, headers=_h(keys["admin"]))
            keys[role] = r.json()["key"]
        yield c, keys


def _h(key):
    return {"X-API-Key": key}


def _map_with_places(c, key, name="town", **map_fields):
    assert c.post("/v1/maps", json={"name": name, "geometry": TINY_GEOMETRY, **map_fields},
                  headers=_h(key)).status_code == 201
    ids = []
    for i in range(PLACES):
        r = c.post(f"/v1/maps/{name}/keyframes", headers=_h(key), files=scan_files(synthetic_scan(i)),
                   data=meta_form(pose=pose_at(100.0 * i, 0.0), session_id="day1", timestamp=float(i)))
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    return ids


def _revisit(c, key, place, add=True, name="town", session="day2"):
    """Localize with the scan of ``place`` again, from another session a little off the first pose."""
    r = c.post(f"/v1/maps/{name}/localize", params={"add": str(add).lower()}, headers=_h(key),
               files=scan_files(synthetic_scan(place)),
               data=meta_form(pose=pose_at(100.0 * place + 1.5, 0.8), session_id=session,
                              timestamp=50.0 + place))
    assert r.status_code == 200, r.text
    return r.json()


def test_localize_records_each_accepted_hit_as_a_closure(setup):
    c, keys = setup
    ids = _map_with_places(c, keys["write"])
    out = _revisit(c, keys["write"], 2)
    accepted = [h for h in out["hits"] if h["accepted"]]
    assert [h["keyframe_id"] for h in accepted] == [ids[2]]
    assert len(out["closures"]) == 1

    listed = c.get("/v1/maps/town/closures", headers=_h(keys["read"]))
    assert listed.status_code == 200
    body = listed.json()
    assert body["next_cursor"] is None and [lc["id"] for lc in body["items"]] == out["closures"]
    (lc,) = body["items"]
    assert (lc["map"], lc["keyframe_id"], lc["matched_keyframe_id"]) == \
        ("town", out["keyframe"]["id"], ids[2])
    hit = accepted[0]
    rel = lc["relative_pose"]
    # what was recorded is the hit's verified registration, unchanged
    assert np.allclose(rel["matrix"], hit["relative_pose"]["matrix"])
    assert np.allclose(rel["information"], hit["relative_pose"]["information"])
    assert rel["verified_overlap"] == pytest.approx(hit["overlap_estimate"])
    assert rel["yaw_deg"] == pytest.approx(hit["relative_pose"]["yaw_deg"])
    assert rel["fitness_rmse_m"] == pytest.approx(hit["relative_pose"]["fitness_rmse_m"])
    assert np.allclose(rel["position"], np.array(rel["matrix"])[:3, 3])
    assert np.allclose(rel["quaternion"], hit["relative_pose"]["quaternion"], atol=1e-9) or \
        np.allclose(rel["quaternion"], -np.array(hit["relative_pose"]["quaternion"]), atol=1e-9)
    assert lc["similarity"] == pytest.approx(hit["similarity"]) and rel["converged"] is True
    assert lc["created_at"] > 0

    # a place the map does not hold records nothing; neither does add=false, even with an accepted hit
    assert _revisit(c, keys["write"], 999)["closures"] == []
    no_add = _revisit(c, keys["write"], 1, add=False)
    assert any(h["accepted"] for h in no_add["hits"]) and no_add["closures"] == []
    assert len(c.get("/v1/maps/town/closures", headers=_h(keys["read"])).json()["items"]) == 1


def test_closures_page_with_cursors_and_refuse_bad_ones(setup):
    c, keys = setup
    _map_with_places(c, keys["write"])
    recorded = [_revisit(c, keys["write"], p)["closures"][0] for p in range(PLACES)]
    seen, cursor = [], None
    while True:
        params = {"limit": 3} | ({"cursor": cursor} if cursor else {})
        page = c.get("/v1/maps/town/closures", params=params, headers=_h(keys["read"])).json()
        seen += [lc["id"] for lc in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == recorded
    keyframe_cursor = c.get("/v1/maps/town/keyframes", params={"limit": 1},
                            headers=_h(keys["read"])).json()["next_cursor"]
    for bad in ("nope", keyframe_cursor):  # garbage, and a cursor of another list
        r = c.get("/v1/maps/town/closures", params={"cursor": bad}, headers=_h(keys["read"]))
        assert (r.status_code, r.json()["code"]) == (400, "bad_cursor")
    r = c.get("/v1/maps/town/closures", params={"limit": 0}, headers=_h(keys["read"]))
    assert r.status_code == 422


def test_unknown_map_and_keys(setup):
    c, keys = setup
    r = c.get("/v1/maps/nowhere/closures", headers=_h(keys["read"]))
    assert (r.status_code, r.json()["code"]) == (404, "map_not_found")
    r = c.get("/v1/maps/nowhere/closures")
    assert (r.status_code, r.json()["code"]) == (401, "missing_api_key")
    r = c.get("/v1/maps/nowhere/closures", headers=_h("cct_wrong"))
    assert (r.status_code, r.json()["code"]) == (401, "invalid_api_key")
    r = c.get("/v1/maps/nowhere/keyframes/1/range-image")
    assert (r.status_code, r.json()["code"]) == (401, "missing_api_key")


def test_deleting_either_keyframe_or_the_map_deletes_its_closures(setup):
    c, keys = setup
    ids = _map_with_places(c, keys["write"])
    new = {p: _revisit(c, keys["write"], p)["keyframe"]["id"] for p in (0, 1, 2)}

    def closures():
        items = c.get("/v1/maps/town/closures", headers=_h(keys["read"])).json()["items"]
        return {(lc["keyframe_id"], lc["matched_keyframe_id"]) for lc in items}

    assert closures() == {(new[p], ids[p]) for p in (0, 1, 2)}
    assert c.delete(f"/v1/maps/town/keyframes/{ids[0]}", headers=_h(keys["write"])).status_code == 204
    assert closures() == {(new[1], ids[1]), (new[2], ids[2])}  # the older end gone
    assert c.delete(f"/v1/maps/town/keyframes/{new[1]}", headers=_h(keys["write"])).status_code == 204
    assert closures() == {(new[2], ids[2])}  # the newer end gone
    # another map's closures stay when this one goes
    _map_with_places(c, keys["write"], name="other")
    _revisit(c, keys["write"], 3, name="other")
    assert c.delete("/v1/maps/town", headers=_h(keys["admin"])).status_code == 204
    assert len(c.get("/v1/maps/other/closures", headers=_h(keys["read"])).json()["items"]) == 1
    # a new map of the old name starts with none
    _map_with_places(c, keys["write"])
    assert closures() == set()


def test_range_image_png(setup):
    c, keys = setup
    ids = _map_with_places(c, keys["write"])
    r = c.get(f"/v1/maps/town/keyframes/{ids[1]}/range-image", headers=_h(keys["read"]))
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = np.asarray(Image.open(io.BytesIO(r.content)))
    assert img.shape == (TINY_SPEC.beams, TINY_SPEC.width) and img.dtype == np.uint8
    assert 0.5 < (img > 0).mean() < 1.0  # mostly returns, a few empty pixels of the sparse scan
    other = np.asarray(Image.open(io.BytesIO(
        c.get(f"/v1/maps/town/keyframes/{ids[2]}/range-image", headers=_h(keys["read"])).content)))
    assert not np.array_equal(img, other)  # each keyframe's own image
    r = c.get("/v1/maps/town/keyframes/999/range-image", headers=_h(keys["read"]))
    assert (r.status_code, r.json()["code"]) == (404, "keyframe_not_found")
    bare = _map_with_places(c, keys["write"], name="bare", keep_range_images=False)
    r = c.get(f"/v1/maps/bare/keyframes/{bare[0]}/range-image", headers=_h(keys["read"]))
    assert (r.status_code, r.json()["code"]) == (404, "range_image_not_stored")
    r = c.get(f"/v1/maps/town/keyframes/{bare[0]}/range-image", headers=_h(keys["read"]))
    assert (r.status_code, r.json()["code"]) == (404, "keyframe_not_found")  # another map's keyframe


def test_png_encoding():
    pixels = np.arange(6 * 5, dtype=np.uint8).reshape(6, 5) * 8
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(grey_png(pixels)))), pixels)
    ranges = np.array([[-1.0, 0.0, 30.0, 60.0, 90.0]], dtype=np.float32)
    grey = np.asarray(Image.open(io.BytesIO(range_image_png(ranges, max_range=60.0))))[0]
    assert grey[0] == grey[1] == 0 and grey[2] > grey[3] > 0 and grey[3] == grey[4]
    with pytest.raises(ValueError):
        grey_png(np.zeros((0, 4), dtype=np.uint8))


def test_viewer_page_needs_no_key_its_api_calls_do(setup):
    c, keys = setup
    assert c.get("/ui", follow_redirects=False).headers["location"].endswith("/ui/")
    for path, kind in (("/ui/", "text/html"), ("/ui/viewer.js", "text/javascript"),
                       ("/ui/viewer.css", "text/css")):
        r = c.get(path)
        assert r.status_code == 200 and r.headers["content-type"].startswith(kind), path
        assert "default-src 'self'" in r.headers["content-security-policy"]
    page = c.get("/ui/").text
    assert 'src="viewer.js"' in page and "http" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")
    assert c.get("/ui/missing.js").status_code == 404
    assert c.get("/v1/maps").status_code == 401
    assert c.get("/v1/maps", headers=_h(keys["read"])).status_code == 200


def _frame(seed):
    return NewKeyframe(pose=np.eye(4), timestamp=float(seed), robot_id="r", session_id="s", tags=[],
                       metadata={}, descriptor=np.ones(4, dtype=np.float32), column_features=b"",
                       range_image=None, model_checksum="x")


def _closure(new, old, overlap=0.5):
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 0.0]
    return NewClosure(keyframe_id=new, matched_id=old, relative_pose=pose, information=np.eye(6) * 7.0,
                      yaw_deg=3.0, verified_overlap=overlap, fitness_rmse_m=None, similarity=0.9)


def test_store_keeps_closures_across_a_reopen_and_skips_deleted_keyframes(tmp_path):
    path = tmp_path / "store.db"
    store = SqliteMapStore(path)
    town = store.create_map("town", TINY_GEOMETRY, "flat", "", True, "x")
    other = store.create_map("other", TINY_GEOMETRY, "flat", "", True, "x")
    a, b, gone = (kf.id for kf in store.add_keyframes(town.id, [_frame(i) for i in range(3)]))
    (elsewhere,) = (kf.id for kf in store.add_keyframes(other.id, [_frame(9)]))
    assert store.delete_keyframe(town.id, gone)
    added = store.add_closures(town.id, [_closure(b, a), _closure(gone, a), _closure(b, elsewhere),
                                         _closure(a, b, overlap=0.7)])
    # the closures naming a deleted keyframe or another map's are skipped; ids in list order
    assert [(lc.keyframe_id, lc.matched_id) for lc in added] == [(b, a), (a, b)]
    assert added[0].id < added[1].id and all(lc.map_id == town.id for lc in added)
    store.close()

    store = SqliteMapStore(path)
    (first,) = store.list_closures(town.id, 0, 1)
    assert (first.id, first.keyframe_id, first.matched_id, first.created_at) == \
        (added[0].id, b, a, added[0].created_at)
    assert (first.yaw_deg, first.verified_overlap, first.similarity) == (3.0, 0.5, 0.9)
    assert first.relative_pose[:3, 3].tolist() == [1.0, 2.0, 0.0] and first.fitness_rmse_m is None
    assert np.array_equal(first.information, np.eye(6) * 7.0)
    assert [lc.id for lc in store.list_closures(town.id, first.id, 10)] == [added[1].id]
    assert store.list_closures(other.id, 0, 10) == []
    store.delete_map(town.id)
    assert store.list_closures(town.id, 0, 10) == []
    store.close()


def test_a_store_from_before_the_closures_table_gets_it(tmp_path):
    import sqlite3

    path = tmp_path / "old.db"
    store = SqliteMapStore(path)
    town = store.create_map("town", TINY_GEOMETRY, "flat", "", True, "x")
    a, b = (kf.id for kf in store.add_keyframes(town.id, [_frame(0), _frame(1)]))
    store.close()
    db = sqlite3.connect(path)
    db.executescript("DROP INDEX closures_map; DROP INDEX closures_keyframe; DROP INDEX closures_matched; "
                     "DROP TABLE closures;")
    db.close()
    store = SqliteMapStore(path)
    assert store.list_closures(town.id, 0, 10) == []
    (added,) = store.add_closures(town.id, [_closure(b, a)])
    assert (added.keyframe_id, added.matched_id) == (b, a)
    assert store.delete_keyframe(town.id, b) and store.list_closures(town.id, 0, 10) == []
    store.close()
