"""Loop closures travel with snapshots, and answer as a pose graph: a real uvicorn process on a loopback port
(service.process.ServiceProcess) driven through service.client and httpx, closures recorded by real
localize calls, the real SQLite store.

A snapshot's closures.jsonl names keyframes by their row in keyframes.jsonl; the import validates every row
before it writes anything and writes the map, its keyframes and closures in one transaction, so a refused
archive leaves no map behind. ``GET /v1/maps/{map}/closures?format=g2o|csv`` goes through
service/pose_graph.py, whose parser reads the g2o back here.
"""

from __future__ import annotations

import csv
import io
import json
import math
import sqlite3
import tarfile

import httpx
import numpy as np
import pytest

from service.client import Client
from service.pose_graph import parse_g2o, planar_information, se2_of
from service.process import ServiceProcess
from service.store.base import NewClosure, NewKeyframe
from service.store.sqlite import SqliteMapStore
from tests.service_util import TINY_GEOMETRY, make_checkpoint, pose_at, synthetic_scan, tar_gz

PLACES = 4
REVISITED = (0, 1, 2)  # one recorded closure each
CAP = 3  # CCTNET_MAX_POSE_GRAPH_CLOSURES of the test server: town's closures fit, one more does not
ARCHIVE = {"content-type": "application/gzip"}
pytestmark = pytest.mark.e2e


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("snapshot-closures")
    model = make_checkpoint(root / "tiny.pt")
    with ServiceProcess(root / "data", model, extra_env={"CCTNET_MAX_POSE_GRAPH_CLOSURES": str(CAP)}) as svc:
        yield svc


@pytest.fixture(scope="module")
def town(service):
    """Map "town": PLACES keyframes of one session, then a revisit of each of REVISITED from another
    session (localize with add=true), each recording one closure."""
    with Client(service.url) as c:
        c.create_map("town", geometry=TINY_GEOMETRY)
        for i in range(PLACES):
            c.add_keyframe("town", pose_at(100.0 * i, 5.0 * i, yaw_deg=10.0 * i), synthetic_scan(i),
                           timestamp=float(i), session_id="day1")
        for p in REVISITED:
            res = c.localize("town", pose_at(100.0 * p + 1.5, 5.0 * p + 0.8, yaw_deg=10.0 * p + 3.0),
                             synthetic_scan(p), add=True, session_id="day2", timestamp=50.0 + p)
            assert len(res.closures) == 1, res
        closures = list(c.list_closures("town"))
    assert len(closures) == len(REVISITED)
    return closures


def _members(archive: bytes) -> dict[str, bytes]:
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        return {m.name: tar.extractfile(m).read() for m in tar.getmembers()}


def _parts(archive: bytes) -> tuple[dict, bytes, list[dict]]:
    """(manifest, keyframes.jsonl bytes, closure rows) of a snapshot."""
    m = _members(archive)
    return (json.loads(m["manifest.json"]), m["keyframes.jsonl"],
            [json.loads(line) for line in m["closures.jsonl"].splitlines()])


def _archive(manifest: dict, rows: bytes, closures: list[dict] | None) -> bytes:
    members = {"manifest.json": json.dumps(manifest).encode(), "keyframes.jsonl": rows}
    if closures is not None:  # NaN is written as the NaN token, as a hand-made archive may hold it
        members["closures.jsonl"] = "".join(json.dumps(r) + "\n" for r in closures).encode()
    return tar_gz(members)


def _import(service, archive: bytes, name: str) -> httpx.Response:
    return httpx.post(f"{service.url}/v1/maps/import", params={"name": name}, content=archive,
                      headers=ARCHIVE, timeout=60)


def test_snapshot_import_keeps_every_closure_with_new_ids(service, town):
    with Client(service.url) as c:
        archive = c.snapshot("town")
        members = _members(archive)
        assert sorted(members) == ["closures.jsonl", "keyframes.jsonl", "manifest.json"]
        manifest, _, rows = _parts(archive)
        assert (manifest["version"], manifest["keyframes"], manifest["closures"]) == \
            (2, PLACES + len(REVISITED), len(REVISITED))
        src_ids = [k.id for k in c.list_keyframes("town")]
        assert [(r["keyframe_row"], r["matched_row"]) for r in rows] == \
            [(src_ids.index(lc["keyframe_id"]), src_ids.index(lc["matched_keyframe_id"])) for lc in town]

        copy = c.import_map(archive, name="town-copy")
        assert copy.keyframes == PLACES + len(REVISITED)
        new_ids = [k.id for k in c.list_keyframes("town-copy")]
        assert set(new_ids).isdisjoint(src_ids)
        new_of = dict(zip(src_ids, new_ids, strict=True))
        copied = list(c.list_closures("town-copy"))
        assert len(copied) == len(town)
        for a, b in zip(town, copied, strict=True):
            assert b["map"] == "town-copy" and b["id"] not in {lc["id"] for lc in town}
            assert (b["keyframe_id"], b["matched_keyframe_id"]) == \
                (new_of[a["keyframe_id"]], new_of[a["matched_keyframe_id"]])
            # float64 through JSON and back: exactly equal
            for key in ("matrix", "information", "yaw_deg", "verified_overlap", "fitness_rmse_m",
                        "quaternion"):
                assert b["relative_pose"][key] == a["relative_pose"][key], key
            assert b["similarity"] == a["similarity"]
        # a snapshot of the copy carries the same closure rows, and the copy outlives its source
        assert _members(c.snapshot("town-copy"))["closures.jsonl"] == members["closures.jsonl"]
        c.delete_map("town-copy")


def _good_extra_row(rows: list[dict]) -> dict:
    """A valid closure row of other keyframes than town's first: the first revisit against place 1."""
    turn = math.radians(20.0)
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]]
    pose[:3, 3] = [1.0, -2.0, 0.1]
    return {**rows[0], "matched_row": 1, "relative_pose": pose.tolist(),
            "information": (np.eye(6) * 40.0).tolist(), "yaw_deg": 20.0, "fitness_rmse_m": None}


def test_hostile_closure_rows_are_refused_and_write_nothing(service, town):
    with Client(service.url) as c:
        manifest, kf_rows, rows = _parts(c.snapshot("town"))
    frames = manifest["keyframes"]
    good = rows[0]
    pose = np.asarray(good["relative_pose"], dtype=np.float64).reshape(4, 4)
    info = np.asarray(good["information"], dtype=np.float64).reshape(6, 6)
    skewed = info.copy()
    skewed[0, 1] += 0.1 * np.abs(info).max()
    indefinite = info.copy()
    indefinite[2, 2] = -np.abs(info).max()
    nan_pose = pose.copy()
    nan_pose[0, 3] = float("nan")
    bad = {  # name: (row, the field the answer must name)
        "index past the keyframes": ({**good, "keyframe_row": frames}, "keyframe_row"),
        "negative index": ({**good, "matched_row": -1}, "matched_row"),
        "index as text": ({**good, "matched_row": "1"}, "matched_row"),
        "index as a bool": ({**good, "keyframe_row": True}, "keyframe_row"),
        "fractional index": ({**good, "keyframe_row": 1.0}, "keyframe_row"),
        "a keyframe with itself": ({**good, "matched_row": good["keyframe_row"]}, "matched_row"),
        "NaN in the pose": ({**good, "relative_pose": nan_pose.reshape(-1).tolist()}, "relative_pose"),
        "3x4 pose": ({**good, "relative_pose": pose[:3].tolist()}, "relative_pose"),
        "15 numbers": ({**good, "relative_pose": pose.reshape(-1)[:15].tolist()}, "relative_pose"),
        "pose of text": ({**good, "relative_pose": [str(v) for v in pose.reshape(-1)]}, "relative_pose"),
        "pose not rigid": ({**good, "relative_pose": (pose * 2).tolist()}, "relative_pose"),
        "5x5 information": ({**good, "information": info[:5, :5].tolist()}, "information"),
        "Infinity in the information": ({**good, "information": [float("inf")] * 36}, "information"),
        "asymmetric information": ({**good, "information": skewed.tolist()}, "information"),
        "indefinite information": ({**good, "information": indefinite.tolist()}, "information"),
        "NaN yaw": ({**good, "yaw_deg": float("nan")}, "yaw_deg"),
        "yaw not the pose's": ({**good, "yaw_deg": good["yaw_deg"] + 5.0}, "yaw_deg"),
        "overlap above 1": ({**good, "verified_overlap": 1.5}, "verified_overlap"),
        "negative similarity": ({**good, "similarity": -0.5}, "similarity"),
        "negative fitness": ({**good, "fitness_rmse_m": -1.0}, "fitness_rmse_m"),
        "unknown field": ({**good, "colour": "red"}, "unknown fields ['colour']"),
        "missing field": ({k: v for k, v in good.items() if k != "similarity"},
                          "missing fields ['similarity']"),
        "not an object": ([1, 2], "row"),
    }
    for name, (row, field) in bad.items():
        # the hostile row comes after a good one: nothing of the archive may be written
        r = _import(service, _archive({**manifest, "closures": 2}, kf_rows, [good, row]), "imp")
        assert (r.status_code, r.json()["code"]) == (400, "bad_snapshot"), (name, r.text)
        assert r.json()["detail"].startswith("row 1 of closures.jsonl: "), (name, r.text)
        assert field in r.json()["detail"], (name, r.text)
    archives = {
        "more closures promised": _archive({**manifest, "closures": 5}, kf_rows, rows),
        "count as a bool": _archive({**manifest, "closures": True}, kf_rows, rows[:1]),
        "no count in a version 2 manifest": _archive({k: v for k, v in manifest.items() if k != "closures"},
                                                     kf_rows, rows),
        "closures in a version 1 archive": _archive({**manifest, "version": 1}, kf_rows, rows),
        "an unknown version": _archive({**manifest, "version": 3}, kf_rows, rows),
        "closures not UTF-8": tar_gz({"manifest.json": json.dumps(manifest).encode(),
                                    "keyframes.jsonl": kf_rows, "closures.jsonl": b"\xff\xfe\n"}),
        "closure row not JSON": tar_gz({"manifest.json": json.dumps({**manifest, "closures": 1}).encode(),
                                      "keyframes.jsonl": kf_rows, "closures.jsonl": b"{nope\n"}),
    }
    for name, archive in archives.items():
        r = _import(service, archive, "imp")
        assert (r.status_code, r.json()["code"]) == (400, "bad_snapshot"), (name, r.text)
    assert httpx.get(f"{service.url}/v1/maps/imp").status_code == 404
    # the untouched archive, with one more valid row, imports whole
    whole = _archive({**manifest, "closures": 4}, kf_rows, [*rows, _good_extra_row(rows)])
    r = _import(service, whole, "imp")
    assert r.status_code == 201, r.text
    with Client(service.url) as c:
        assert len(list(c.list_closures("imp"))) == 4
        c.delete_map("imp")


def test_archives_without_closures_still_import(service, town):
    with Client(service.url) as c:
        manifest, kf_rows, _ = _parts(c.snapshot("town"))
        old = {k: v for k, v in manifest.items() if k != "closures"} | {"version": 1}
        none = {**manifest, "closures": 0}
        for name, archive in (("old", _archive(old, kf_rows, None)), ("bare", _archive(none, kf_rows, None)),
                              ("empty", _archive(none, kf_rows, []))):
            r = _import(service, archive, name)
            assert r.status_code == 201, (name, r.text)
            assert r.json()["stats"]["keyframes"] == manifest["keyframes"]
            assert list(c.list_closures(name)) == []
            assert c.pose_graph(name) == ""
            c.delete_map(name)


def test_g2o_and_csv_answer_the_json_closures(service, town):
    with Client(service.url) as c:
        poses = {k.id: k.pose.matrix for k in c.list_keyframes("town")}
        stamps = {k.id: k.timestamp for k in c.list_keyframes("town")}
        text = c.pose_graph("town", "g2o")
        table = c.pose_graph("town", "csv")
    vertices, edges = parse_g2o(text)
    named = sorted({i for lc in town for i in (lc["keyframe_id"], lc["matched_keyframe_id"])})
    assert [v.id for v in vertices] == named  # the keyframes the closures name, no others
    for v in vertices:
        assert (v.x, v.y, v.theta) == pytest.approx(se2_of(poses[v.id]), abs=1e-6)
    assert len(edges) == len(town)
    for lc, e in zip(town, edges, strict=True):  # in the order recorded, from the matched keyframe
        assert (e.source, e.target) == (lc["matched_keyframe_id"], lc["keyframe_id"])
        rel = lc["relative_pose"]
        assert (e.dx, e.dy, e.dtheta) == pytest.approx(se2_of(np.asarray(rel["matrix"])), abs=1e-7)
        want = planar_information(np.asarray(rel["information"]))
        assert np.allclose(e.information, want, rtol=1e-7, atol=1e-9 * np.abs(want).max())
    rows = list(csv.DictReader(io.StringIO(table)))
    assert len(rows) == len(town)
    for lc, row in zip(town, rows, strict=True):
        matrix = np.asarray(lc["relative_pose"]["matrix"])
        assert (int(row["query_id"]), int(row["keyframe_id"])) == \
            (lc["keyframe_id"], lc["matched_keyframe_id"])
        assert float(row["query_stamp"]) == stamps[lc["keyframe_id"]]
        assert float(row["keyframe_stamp"]) == stamps[lc["matched_keyframe_id"]]
        assert [float(row[k]) for k in ("dx", "dy", "dz")] == pytest.approx(matrix[:3, 3].tolist(), abs=1e-7)
        assert float(row["dyaw_deg"]) == pytest.approx(lc["relative_pose"]["yaw_deg"], abs=1e-6)
        assert float(row["overlap"]) == pytest.approx(lc["relative_pose"]["verified_overlap"])
    url = f"{service.url}/v1/maps/town/closures"
    for fmt, media in (("g2o", "text/plain"), ("csv", "text/csv")):
        r = httpx.get(url, params={"format": fmt})
        assert r.status_code == 200 and r.headers["content-type"].startswith(media), r.headers
        assert f'filename="town-closures.{fmt}"' in r.headers["content-disposition"]
    r = httpx.get(url)  # JSON stays the default
    assert r.headers["content-type"] == "application/json" and len(r.json()["items"]) == len(town)


def test_pose_graph_refusals(service, town):
    url = f"{service.url}/v1/maps/town/closures"
    for params in ({"format": "g2o", "cursor": "bGM6MQ"}, {"format": "csv", "limit": 2}):
        r = httpx.get(url, params=params)
        assert (r.status_code, r.json()["code"]) == (400, "not_paged"), r.text
    r = httpx.get(url, params={"format": "xml"})
    assert (r.status_code, r.json()["code"]) == (422, "validation_error")
    r = httpx.get(f"{service.url}/v1/maps/nowhere/closures", params={"format": "g2o"})
    assert (r.status_code, r.json()["code"]) == (404, "map_not_found")
    # a map of CAP + 1 closures: the pose graph refuses it, the JSON list pages through it
    with Client(service.url) as c:
        manifest, kf_rows, rows = _parts(c.snapshot("town"))
    busy = _archive({**manifest, "closures": CAP + 1}, kf_rows, [*rows, _good_extra_row(rows)])
    assert _import(service, busy, "busy").status_code == 201
    busy_url = f"{service.url}/v1/maps/busy/closures"
    for fmt in ("g2o", "csv"):
        r = httpx.get(busy_url, params={"format": fmt})
        assert (r.status_code, r.json()["code"]) == (400, "too_many_closures"), r.text
        assert str(CAP) in r.json()["detail"]
    with Client(service.url) as c:
        assert len(list(c.list_closures("busy", page_size=2))) == CAP + 1
        c.delete_map("busy")


def _frame(seed: int) -> NewKeyframe:
    return NewKeyframe(pose=np.eye(4), timestamp=float(seed), robot_id="r", session_id="s", tags=[],
                       metadata={}, descriptor=np.ones(4, dtype=np.float32), column_features=b"",
                       range_image=None, model_checksum="x")


def _closure(new: int, old: int) -> NewClosure:
    return NewClosure(keyframe_id=new, matched_id=old, relative_pose=np.eye(4), information=np.eye(6) * 3.0,
                      yaw_deg=0.0, verified_overlap=0.8, fitness_rmse_m=0.1, similarity=0.9)


def test_create_map_writes_closures_by_row_index_in_its_transaction(tmp_path):
    path = tmp_path / "store.db"
    store = SqliteMapStore(path)
    store.create_map("first", TINY_GEOMETRY, "flat", "", True, "x", keyframes=[_frame(0)])  # ids start past 1
    m = store.create_map("copy", TINY_GEOMETRY, "flat", "", True, "x",
                         keyframes=[_frame(i) for i in range(3)], closures=[_closure(2, 0), _closure(1, 2)])
    ids = [kf.id for kf in store.list_keyframes(m.id, 0, 10)]
    got = store.list_closures(m.id, 0, 10)
    assert [(lc.keyframe_id, lc.matched_id) for lc in got] == [(ids[2], ids[0]), (ids[1], ids[2])]
    assert got[0].id < got[1].id and got[0].fitness_rmse_m == 0.1
    with pytest.raises(ValueError):
        store.create_map("half", TINY_GEOMETRY, "flat", "", True, "x", keyframes=[_frame(0), _frame(1)],
                         closures=[_closure(1, 0), _closure(0, 2)])
    assert store.get_map("half") is None
    store.close()
    db = sqlite3.connect(path)  # the refused map's keyframes and first closure were rolled back with it
    assert db.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0] == 4
    assert db.execute("SELECT COUNT(*) FROM closures").fetchone()[0] == 2
    db.close()
