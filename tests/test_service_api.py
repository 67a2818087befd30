"""In-process API tests (TestClient with the lifespan): every endpoint, every error path's status and code."""

import base64
import io
import json
import tarfile

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.formats import write_npy, write_pcd, write_ply
from model.range_image import range_image
from service.app import create_app
from service.config import Settings
from tests.service_util import (
    TINY_GEOMETRY,
    TINY_SPEC,
    make_checkpoint,
    meta_form,
    pose_at,
    rotate_z,
    scan_files,
    synthetic_scan,
)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


def _settings(tmp_path, checkpoint, **kw):
    return Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=False, **kw)


@pytest.fixture
def client(tmp_path, checkpoint):
    with TestClient(
        create_app(
            _settings(
                tmp_path,
                checkpoint,
                max_points=20_000,
                max_body_bytes=400_000,
                max_json_points=50,
                max_k=20,
                max_batch_scans=4,
            )
        )
    ) as c:
        yield c


def _map(client, name="town", **kw):
    r = client.post("/v1/maps", json={"name": name, "geometry": TINY_GEOMETRY, **kw})
    assert r.status_code == 201, r.text
    return r.json()


def _add(client, seed, x=0.0, y=0.0, session="s1", t=0.0, name="town", **meta):
    r = client.post(
        f"/v1/maps/{name}/keyframes",
        files=scan_files(synthetic_scan(seed)),
        data=meta_form(pose=pose_at(x, y), session_id=session, timestamp=t, **meta),
    )
    assert r.status_code == 201, r.text
    return r.json()


def _query(client, points, name="town", **meta):
    return client.post(f"/v1/maps/{name}/query", files=scan_files(points), data=meta_form(**meta))


def _err(r, status, code):
    assert r.status_code == status, r.text
    body = r.json()
    assert body["code"] == code, body
    assert body["detail"]


# ----------------------------------------------------------------------------------------------- system
def test_health_ready_model_metrics(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    assert client.get("/readyz").json()["ready"] is True
    info = client.get("/v1/model").json()
    assert (info["input_height"], info["input_width"], info["descriptor_dim"]) == (16, 64, 32)
    assert len(info["checksum"]) == 64
    _map(client)
    _add(client, 1)
    text = client.get("/metrics").text
    assert 'cctnet_map_keyframes{map="town"} 1.0' in text
    assert "cctnet_inference_batch_size_count" in text
    assert 'route="/v1/maps/{map_name}/keyframes"' in text


# ----------------------------------------------------------------------------------------------- maps
def test_map_lifecycle_and_pagination(client):
    for name in ("c-map", "a-map", "b.map"):
        _map(client, name)
    _err(client.post("/v1/maps", json={"name": "a-map", "geometry": TINY_GEOMETRY}), 409, "map_exists")
    page = client.get("/v1/maps", params={"limit": 2}).json()
    assert [m["name"] for m in page["items"]] == ["a-map", "b.map"]
    page2 = client.get("/v1/maps", params={"limit": 2, "cursor": page["next_cursor"]}).json()
    assert [m["name"] for m in page2["items"]] == ["c-map"] and page2["next_cursor"] is None
    got = client.get("/v1/maps/b.map").json()
    assert got["stats"] == {"keyframes": 0, "bytes": 0} and got["needs_reembed"] is False
    assert client.delete("/v1/maps/b.map").status_code == 204
    _err(client.get("/v1/maps/b.map"), 404, "map_not_found")
    _err(client.delete("/v1/maps/b.map"), 404, "map_not_found")
    _err(client.get("/v1/maps", params={"cursor": "!!!"}), 400, "bad_cursor")


@pytest.mark.parametrize(
    ("body", "status", "code"),
    [
        ({"name": "Bad Name", "geometry": TINY_GEOMETRY}, 422, "validation_error"),
        ({"name": "../x", "geometry": TINY_GEOMETRY}, 422, "validation_error"),
        # +30 to +60 deg: no row of the 16x64 model's +10 to -20 deg input (other image sizes are resampled)
        ({"name": "sky", "geometry": {**TINY_GEOMETRY, "width": 90, "fov_up_deg": 60.0,
                                      "fov_down_deg": -30.0}}, 422, "geometry_mismatch"),
        # 1024 x 8192: more pixels than the service resamples
        ({"name": "huge", "geometry": {**TINY_GEOMETRY, "beams": 1024, "width": 8192}}, 422,
         "geometry_mismatch"),
        ({"name": "nope", "sensor": "NOPE-1"}, 422, "unknown_sensor"),
        ({"name": "x", "geometry": {**TINY_GEOMETRY, "fov_up_deg": -30.0}}, 422, "bad_geometry"),
        ({"name": "x", "geometry": TINY_GEOMETRY, "index_kind": "ivf"}, 422, "validation_error"),
        ({"name": "x", "sensor": "VLP-16", "geometry": TINY_GEOMETRY}, 422, "validation_error"),
        (
            {
                "name": "x",
                "geometry": TINY_GEOMETRY,
                "store_column_features": False,
                "keep_range_images": False,
            },
            422,
            "validation_error",
        ),
    ],
)
def test_map_create_errors(client, body, status, code):
    _err(client.post("/v1/maps", json=body), status, code)
    assert client.get("/v1/maps").json()["items"] == []  # nothing written


def test_a_sensor_of_another_image_size_is_resampled_onto_the_models_input(client):
    """An HDL-64E map on the 16x64 model: scans are projected 64x900, resampled to 16x64, kept and found."""
    from model.canonical import canonical_range_image
    from model.range_image import PRESETS

    hdl = PRESETS["HDL-64E"]
    assert client.post("/v1/maps", json={"name": "hdl", "sensor": "HDL-64E"}).status_code == 201
    scans = [synthetic_scan(seed, spec=hdl) for seed in (1, 2)]
    for k, pts in enumerate(scans):
        r = client.post("/v1/maps/hdl/keyframes", files=scan_files(pts),
                        data=meta_form(pose=pose_at(10.0 * k, 0.0), session_id="s", timestamp=float(k)))
        assert r.status_code == 201, r.text
    # The descriptor of a resampled scan is that of its canonical image uploaded as a 16x64 range image.
    direct = client.post("/v1/descriptors", files={"scan": ("u.npy", write_npy(
        canonical_range_image(scans[1], hdl, TINY_SPEC)))}).json()["descriptor"]
    via = client.post("/v1/descriptors", files=scan_files(scans[1]), data=meta_form(sensor="HDL-64E"))
    assert via.status_code == 200, via.text
    np.testing.assert_allclose(via.json()["descriptor"], direct, atol=1e-5)
    hits = _query(client, scans[1], name="hdl", k=2).json()["hits"]
    assert hits[0]["pose"]["position"][0] == pytest.approx(10.0)
    # its snapshot keeps the resampled 16x64 images, and the import takes them back under the same rules
    archive = client.get("/v1/maps/hdl/snapshot")
    assert archive.status_code == 200
    r = client.post("/v1/maps/import", params={"name": "hdl_copy"}, content=archive.content,
                    headers={"content-type": "application/gzip"})
    assert r.status_code == 201, r.text
    copied = _query(client, scans[1], name="hdl_copy", k=2).json()["hits"]
    assert [h["timestamp"] for h in copied] == [h["timestamp"] for h in hits]


def test_map_defaults_to_the_models_sensor(client):
    r = client.post("/v1/maps", json={"name": "default"})
    assert r.status_code == 201 and r.json()["geometry"]["beams"] == TINY_SPEC.beams


# ----------------------------------------------------------------------------------------------- keyframes
@pytest.mark.parametrize(
    "fmt",
    [
        "kitti",
        "pcd",
        "pcd_ascii",
        "ply",
        "ply_ascii",
        "npy",
        "range_npy",
        "json",
        "raw",
        "raw_ply",
        "raw_query",
    ],
)
def test_every_input_format_gives_the_same_descriptor(client, fmt):
    pts = synthetic_scan(5)
    ref = client.post("/v1/descriptors", files=scan_files(pts)).json()["descriptor"]
    small = pts[:40]
    if fmt == "json":
        ref = client.post("/v1/descriptors", files=scan_files(small)).json()["descriptor"]
        r = client.post("/v1/descriptors", json={"points": small.tolist()})
    elif fmt == "raw":
        r = client.post(
            "/v1/descriptors", content=pts.tobytes(), headers={"content-type": "application/octet-stream"}
        )
    elif fmt == "raw_ply":  # the content type names the format; the body has no file name
        r = client.post(
            "/v1/descriptors", content=write_ply(pts), headers={"content-type": "application/x-ply"}
        )
    elif fmt == "raw_query":  # ?format= names it
        r = client.post(
            "/v1/descriptors",
            content=write_pcd(pts, binary=False),
            params={"format": "pcd"},
            headers={"content-type": "application/octet-stream"},
        )
    else:
        data = {
            "kitti": pts.tobytes(),
            "pcd": write_pcd(pts),
            "pcd_ascii": write_pcd(pts, binary=False),
            "ply": write_ply(pts),
            "ply_ascii": write_ply(pts, binary=False),
            "npy": write_npy(pts),
            "range_npy": write_npy(range_image(pts, TINY_SPEC)),
        }[fmt]
        r = client.post("/v1/descriptors", files={"scan": ("upload", data)})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(r.json()["descriptor"], ref, atol=1e-5)


def test_add_get_list_delete_keyframes(client):
    _map(client)
    ids = [_add(client, s, x=s, tags=["t"], metadata={"frame": s})["id"] for s in range(5)]
    kf = client.get(f"/v1/maps/town/keyframes/{ids[2]}").json()
    assert (
        kf["pose"]["position"] == [2.0, 0.0, 0.0] and kf["metadata"] == {"frame": 2} and kf["tags"] == ["t"]
    )
    assert kf["has_range_image"] is True
    assert not {"verified", "accepted", "relative_pose"} & set(kf)  # a keyframe is not a query's hit
    seen, cursor = [], None
    while True:
        page = client.get(
            "/v1/maps/town/keyframes", params={"limit": 2, **({"cursor": cursor} if cursor else {})}
        )
        seen += [k["id"] for k in page.json()["items"]]
        cursor = page.json()["next_cursor"]
        if cursor is None:
            break
    assert seen == ids
    assert client.delete(f"/v1/maps/town/keyframes/{ids[0]}").status_code == 204
    _err(client.get(f"/v1/maps/town/keyframes/{ids[0]}"), 404, "keyframe_not_found")
    _err(client.delete(f"/v1/maps/town/keyframes/{ids[0]}"), 404, "keyframe_not_found")
    hits = _query(client, synthetic_scan(0), k=10).json()["hits"]
    assert ids[0] not in [h["keyframe_id"] for h in hits] and len(hits) == 4
    assert client.get("/v1/maps/town").json()["stats"]["keyframes"] == 4


def test_pose_forms_agree(client):
    _map(client)
    q = pose_at(3.0, 4.0, yaw_deg=30.0)
    a = _add(client, 1, **{})  # identity-ish reference
    m = np.eye(4)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [3.0, 4.0, 0.0]
    r1 = client.post("/v1/maps/town/keyframes", files=scan_files(synthetic_scan(1)), data=meta_form(pose=q))
    r2 = client.post(
        "/v1/maps/town/keyframes",
        files=scan_files(synthetic_scan(1)),
        data=meta_form(pose={"matrix": m.tolist()}),
    )
    np.testing.assert_allclose(r1.json()["pose"]["matrix"], r2.json()["pose"]["matrix"], atol=1e-9)
    assert r1.json()["pose"]["yaw_deg"] == pytest.approx(30.0)
    assert a["pose"]["yaw_deg"] == 0.0


def test_batch_insert_is_all_or_nothing(client):
    _map(client)
    metas = [{"pose": pose_at(i, 0), "timestamp": i} for i in range(3)]
    files = [("scan", ("a.bin", synthetic_scan(i).tobytes())) for i in range(3)]
    r = client.post("/v1/maps/town/keyframes/batch", files=files, data=meta_form(keyframes=metas))
    assert r.status_code == 201, r.text
    assert [k["timestamp"] for k in r.json()["items"]] == [0, 1, 2]
    bad = [*files[:2], ("scan", ("b.bin", b"\x00" * 17))]
    _err(
        client.post("/v1/maps/town/keyframes/batch", files=bad, data=meta_form(keyframes=metas)),
        400,
        "bad_kitti_bin",
    )
    _err(
        client.post("/v1/maps/town/keyframes/batch", files=files[:2], data=meta_form(keyframes=metas)),
        400,
        "scan_count_mismatch",
    )
    five = [("scan", ("a.bin", synthetic_scan(i).tobytes())) for i in range(5)]
    _err(
        client.post("/v1/maps/town/keyframes/batch", files=five, data=meta_form(keyframes=[metas[0]] * 5)),
        413,
        "batch_too_large",
    )
    _err(
        client.post(
            "/v1/maps/town/keyframes/batch",
            content=b"x",
            headers={"content-type": "application/octet-stream"},
        ),
        415,
        "unsupported_media_type",
    )
    assert client.get("/v1/maps/town").json()["stats"]["keyframes"] == 3


def _add_raw(client, content, headers=None, params=None, files=None, data=None):
    return client.post(
        "/v1/maps/town/keyframes",
        content=content,
        headers=headers or {},
        params=params,
        files=files,
        data=data,
    )


def test_keyframe_error_paths_write_nothing(client):
    _map(client)
    pose = json.dumps({"pose": pose_at(0, 0)})
    raw = {"content-type": "application/octet-stream"}
    cases = [
        (_add_raw(client, b"\x00" * 15, raw, {"meta": pose}), 400, "bad_kitti_bin"),
        (_add_raw(client, b"", raw, {"meta": pose}), 400, "empty_body"),
        (_add_raw(client, synthetic_scan(1).tobytes(), raw, {"meta": "{}"}), 422, "validation_error"),
        (_add_raw(client, synthetic_scan(1).tobytes(), raw, {"meta": "{not json"}), 422, "validation_error"),
        (
            _add_raw(client, synthetic_scan(1).tobytes(), raw, {"meta": pose, "format": "las"}),
            400,
            "unknown_format",
        ),
        (_add_raw(client, b"x" * 400_001, raw, {"meta": pose}), 413, "body_too_large"),
        (
            _add_raw(client, np.zeros((20_001, 4), np.float32).tobytes()[:320_016], raw, {"meta": pose}),
            413,
            "too_many_points",
        ),
        (
            _add_raw(client, (np.ones((100, 4), np.float32) * 1000).tobytes(), raw, {"meta": pose}),
            422,
            "empty_scan",
        ),  # every point beyond max_range
        (_add_raw(client, write_npy(np.ones((8, 8))), raw, {"meta": pose}), 422, "range_image_shape"),
        (client.post("/v1/maps/town/keyframes", json={"pose": pose_at(0, 0)}), 400, "missing_scan"),
        (
            client.post("/v1/maps/town/keyframes", json={"pose": pose_at(0, 0), "points": [[1.0] * 4] * 51}),
            413,
            "too_many_points",
        ),
        (
            client.post("/v1/maps/town/keyframes", json={"pose": pose_at(0, 0), "points": [[1.0, 2.0]]}),
            400,
            "bad_points",
        ),
        (
            client.post(
                "/v1/maps/town/keyframes", data=meta_form(pose=pose_at(0, 0)), files={"other": ("x", b"1")}
            ),
            400,
            "missing_scan",
        ),
        (
            client.post(
                "/v1/maps/town/keyframes",
                files=scan_files(synthetic_scan(1)),
                data=meta_form(pose={"matrix": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}),
            ),
            422,
            "validation_error",
        ),
        (
            client.post(
                "/v1/maps/town/keyframes",
                files=scan_files(synthetic_scan(1)),
                data=meta_form(pose={"position": [0, 0, 0], "quaternion": [0, 0, 0, 0]}),
            ),
            422,
            "validation_error",
        ),
        (
            client.post(
                "/v1/maps/nomap/keyframes",
                files=scan_files(synthetic_scan(1)),
                data=meta_form(pose=pose_at(0, 0)),
            ),
            404,
            "map_not_found",
        ),
        (
            client.post(
                "/v1/maps/town/keyframes",
                content=b"--xx\r\nContent-Disposition: form-data\r\n\r\n",
                headers={"content-type": "multipart/form-data"},
            ),
            400,
            "bad_multipart",
        ),
    ]
    for r, status, code in cases:
        _err(r, status, code)
    assert client.get("/v1/maps/town").json()["stats"]["keyframes"] == 0


# ----------------------------------------------------------------------------------------------- query
def test_a_model_with_the_azimuth_spectrum_serves_its_longer_descriptor(tmp_path):
    """The index, /v1/model and /v1/descriptors take the model's output size, not the NetVLAD part's."""
    model_path = make_checkpoint(tmp_path / "spectrum.pt", spectrum_bins=4)
    with TestClient(create_app(_settings(tmp_path, model_path))) as client:
        dim = client.get("/v1/model").json()["descriptor_dim"]
        assert dim == 32 + 16 * 4
        r = client.post("/v1/descriptors", content=synthetic_scan(3).tobytes(),
                        headers={"content-type": "application/octet-stream"})
        assert len(r.json()["descriptor"]) == dim
        _map(client)
        ids = [_add(client, s, x=10 * s)["id"] for s in range(4)]
        for s in range(4):
            top = _query(client, synthetic_scan(s), k=2, rerank=False, min_separation_m=0).json()["hits"][0]
            assert top["keyframe_id"] == ids[s] and top["similarity"] == pytest.approx(1.0, abs=1e-5)


@pytest.mark.parametrize("stored_features", [True, False])
def test_query_returns_the_inserted_scan_first_with_yaw(client, stored_features):
    # The descriptor path (rerank=false: tests/test_rerank_service.py covers re-ranking): the yaw comes from
    # the column features, stored or (stored_features=False) recomputed from the stored range images.
    _map(client, store_column_features=stored_features)
    ids = [_add(client, s, x=10 * s)["id"] for s in range(8)]
    for s in (0, 3, 7):
        r = _query(client, synthetic_scan(s), k=3, rerank=False, min_separation_m=0)  # similarity order
        assert r.status_code == 200
        body = r.json()
        assert body["ranking"] == "descriptor"
        top = body["hits"][0]
        assert top["keyframe_id"] == ids[s]
        assert top["similarity"] == pytest.approx(1.0, abs=1e-5)
        # verified (the map keeps range images): the overlap estimate is the registration's verified overlap
        assert top["verified"] and top["overlap_estimate"] == top["relative_pose"]["verified_overlap"]
        assert abs(top["yaw_deg"]) < 1e-6 + 360 / TINY_SPEC.width / 2
        sims = [h["similarity"] for h in body["hits"]]
        assert sims == sorted(sims, reverse=True) and all(0 <= v <= 1 for v in sims)
        assert set(body["timings"]) == {"decode_ms", "encode_ms", "search_ms", "rerank_ms", "total_ms"}
        assert body["timings"]["rerank_ms"] == 0.0
    # The same place seen rotated by 90 degrees: the yaw comes back as 90 (16 columns of 5.625 deg).
    top = _query(client, rotate_z(synthetic_scan(3), 90.0), k=1, rerank=False).json()["hits"][0]
    assert top["keyframe_id"] == ids[3]
    assert top["yaw_deg"] == pytest.approx(90.0, abs=360 / TINY_SPEC.width)


def test_query_filters(client):
    _map(client)
    ids = [_add(client, s, x=10.0 * s, session="s1", t=float(s))["id"] for s in range(6)]
    other = _add(client, 0, x=0.0, session="s2", t=100.0)["id"]  # same scan as ids[0], another session
    q = synthetic_scan(0)

    def top_ids(**meta):
        r = _query(client, q, k=10, **meta)
        assert r.status_code == 200, r.text
        return [h["keyframe_id"] for h in r.json()["hits"]]

    assert set(top_ids()[:2]) == {ids[0], other}
    got = top_ids(session_id="s1", timestamp=1.0, filters={"exclude_session_within_s": 2.5})
    assert not {ids[0], ids[1], ids[2], ids[3]} & set(got) and {ids[4], ids[5], other} <= set(got)
    got = top_ids(session_id="s1", filters={"exclude_session_last_n": 2})
    assert not {ids[4], ids[5]} & set(got) and ids[3] in got
    assert other not in top_ids(filters={"exclude_ids": [other]})
    got = top_ids(filters={"pose_prior": pose_at(20.0, 0.0), "radius_m": 10.5})
    assert set(got) == {ids[1], ids[2], ids[3]}
    sims = {h["keyframe_id"]: h["similarity"] for h in _query(client, q, k=10).json()["hits"]}
    cut = sorted(sims.values())[3]
    assert set(top_ids(filters={"min_similarity": cut})) == {k for k, v in sims.items() if v >= cut}
    _err(_query(client, q, k=10, filters={"exclude_session_last_n": 2}), 422, "validation_error")
    _err(
        _query(client, q, k=10, session_id="s1", filters={"exclude_session_within_s": 2}),
        422,
        "validation_error",
    )
    _err(_query(client, q, filters={"radius_m": 3}), 422, "validation_error")
    _err(_query(client, q, k=21), 422, "k_too_large")
    _err(_query(client, q, k=0), 422, "validation_error")
    _err(_query(client, q, name="nomap"), 404, "map_not_found")


def test_hnsw_map_answers_like_flat(client):
    _map(client, "flat")
    _map(client, "graph", index_kind="hnsw")
    for s in range(12):
        _add(client, s, x=s, name="flat")
        _add(client, s, x=s, name="graph")
    for s in (2, 9):
        a = _query(client, synthetic_scan(s), name="flat", k=3).json()["hits"]
        b = _query(client, synthetic_scan(s), name="graph", k=3).json()["hits"]
        assert [h["timestamp"] for h in a] == [h["timestamp"] for h in b]
        assert a[0]["pose"]["position"] == b[0]["pose"]["position"] == [float(s), 0.0, 0.0]


def test_localize_queries_then_adds(client):
    _map(client)
    first = _add(client, 4, x=1.0, session="s1", t=0.0)["id"]
    meta = {"pose": pose_at(1.0, 0.0), "session_id": "s2", "timestamp": 50.0, "k": 3}
    r = client.post("/v1/maps/town/localize", files=scan_files(synthetic_scan(4)), data=meta_form(**meta))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["hits"][0]["keyframe_id"] == first  # the new keyframe is not among the hits
    assert body["keyframe"]["id"] != first and body["keyframe"]["session_id"] == "s2"
    r = client.post(
        "/v1/maps/town/localize",
        params={"add": "false"},
        files=scan_files(synthetic_scan(4)),
        data=meta_form(**meta),
    )
    assert r.json()["keyframe"] is None
    assert client.get("/v1/maps/town").json()["stats"]["keyframes"] == 2


# ----------------------------------------------------------------------------------------------- snapshots
def test_snapshot_roundtrip_and_reembed(client):
    _map(client)
    ids = [_add(client, s, x=s)["id"] for s in range(4)]
    archive = client.get("/v1/maps/town/snapshot")
    assert archive.status_code == 200 and archive.headers["content-type"] == "application/gzip"
    r = client.post(
        "/v1/maps/import",
        params={"name": "copy"},
        content=archive.content,
        headers={"content-type": "application/gzip"},
    )
    assert r.status_code == 201, r.text
    assert r.json()["stats"]["keyframes"] == 4
    a = _query(client, synthetic_scan(2), k=4).json()["hits"]
    b = _query(client, synthetic_scan(2), name="copy", k=4).json()["hits"]
    assert [h["timestamp"] for h in a] == [h["timestamp"] for h in b]
    assert [h["similarity"] for h in a] == pytest.approx([h["similarity"] for h in b])
    _err(client.post("/v1/maps/import", content=archive.content), 409, "map_exists")
    re = client.post("/v1/maps/town/reembed")
    assert re.status_code == 200 and re.json()["reembedded"] == 4
    top = _query(client, synthetic_scan(2), k=1).json()["hits"][0]
    assert top["keyframe_id"] == ids[2] and top["similarity"] == pytest.approx(1.0, abs=1e-4)


def test_reembed_refused_without_range_images(client):
    _map(client, keep_range_images=False)
    _add(client, 1)
    assert client.get("/v1/maps/town/keyframes").json()["items"][0]["has_range_image"] is False
    _err(client.post("/v1/maps/town/reembed"), 409, "range_images_missing")


def _tar(members, mode="w:gz"):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode=mode) as tar:
        for name, data, kind in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            if kind == "link":
                info.type, info.linkname, info.size = tarfile.SYMTYPE, "/etc/passwd", 0
            tar.addfile(info, io.BytesIO(data) if kind != "link" else None)
    return buf.getvalue()


def _snapshot_of_one_keyframe(client) -> tuple[bytes, bytes, bytes]:
    """A map "town" with one keyframe; its snapshot archive, manifest and keyframe rows (bytes)."""
    _map(client)
    _add(client, 1)
    good = client.get("/v1/maps/town/snapshot").content
    with tarfile.open(fileobj=io.BytesIO(good)) as tar:
        return good, tar.extractfile("manifest.json").read(), tar.extractfile("keyframes.jsonl").read()


def test_import_rejects_unsafe_archives(client):
    good, manifest, rows = _snapshot_of_one_keyframe(client)
    cases = [
        (
            _tar([("../manifest.json", manifest, "file"), ("keyframes.jsonl", rows, "file")]),
            400,
            "unsafe_archive_path",
        ),
        (_tar([("/abs/manifest.json", manifest, "file")]), 400, "unsafe_archive_path"),
        (_tar([("manifest.json", b"", "link"), ("keyframes.jsonl", rows, "file")]), 400, "bad_snapshot"),
        (_tar([("manifest.json", manifest, "file"), ("extra.txt", b"x", "file")]), 400, "bad_snapshot"),
        (_tar([("manifest.json", manifest, "file")]), 400, "bad_snapshot"),
        (
            _tar([("manifest.json", manifest, "file"), ("keyframes.jsonl", b"\0" * 3_000_000, "file")]),
            413,
            "decompression_bomb",
        ),
        (_tar([("manifest.json", b"{}", "file"), ("keyframes.jsonl", rows, "file")]), 400, "bad_snapshot"),
        (
            _tar([("manifest.json", manifest, "file"), ("keyframes.jsonl", rows + rows, "file")]),
            400,
            "bad_snapshot",
        ),  # more rows than the manifest says
        (
            _tar([("manifest.json", manifest, "file"), ("keyframes.jsonl", b'{"pose": 1}\n', "file")]),
            400,
            "bad_snapshot",
        ),
        (b"not an archive at all", 400, "bad_snapshot"),
    ]
    for data, status, code in cases:
        _err(client.post("/v1/maps/import", params={"name": "imp"}, content=data), status, code)
    _err(client.post("/v1/maps/import", params={"name": "Bad Name"}, content=good), 422, "validation_error")
    assert [m["name"] for m in client.get("/v1/maps").json()["items"]] == ["town"]


def test_import_rejects_blobs_of_the_wrong_shape(client):
    from service import codec

    _, manifest, rows = _snapshot_of_one_keyframe(client)
    row = json.loads(rows)
    image = codec.decode_range_image(base64.b64decode(row["range_image"]))
    features = codec.decode_features(base64.b64decode(row["column_features"]))
    bad_rows = [
        {**row, "range_image": base64.b64encode(codec.encode_range_image(image[:, :-1])).decode()},
        {**row, "column_features": base64.b64encode(codec.encode_features(features[:-1])).decode()},
    ]
    for bad in bad_rows:
        archive = _tar([("manifest.json", manifest, "file"),
                        ("keyframes.jsonl", json.dumps(bad).encode(), "file")])
        r = client.post("/v1/maps/import", params={"name": "imp"}, content=archive)
        _err(r, 400, "bad_snapshot")
        assert "row 0" in r.json()["detail"]
    assert [m["name"] for m in client.get("/v1/maps").json()["items"]] == ["town"]


def test_snapshot_of_another_model_needs_reembed(tmp_path, checkpoint):
    other = make_checkpoint(tmp_path / "other.pt", seed=1)
    with TestClient(create_app(_settings(tmp_path / "a", other))) as c:
        _map(c)
        for s in range(3):
            _add(c, s)
        archive = c.get("/v1/maps/town/snapshot").content
    with TestClient(create_app(_settings(tmp_path / "b", checkpoint))) as c:
        r = c.post("/v1/maps/import", content=archive)
        assert r.status_code == 201 and r.json()["needs_reembed"] is True
        _err(_query(c, synthetic_scan(1)), 409, "map_needs_reembed")
        _err(
            c.post(
                "/v1/maps/town/keyframes",
                files=scan_files(synthetic_scan(1)),
                data=meta_form(pose=pose_at(0, 0)),
            ),
            409,
            "map_needs_reembed",
        )
        assert c.post("/v1/maps/town/reembed").json()["reembedded"] == 3
        top = _query(c, synthetic_scan(1), k=1).json()["hits"][0]
        assert top["similarity"] == pytest.approx(1.0, abs=1e-4) and top["timestamp"] == 0.0


# ----------------------------------------------------------------------------------------------- restart
def test_restart_keeps_maps_keyframes_and_answers(tmp_path, checkpoint):
    settings = _settings(tmp_path, checkpoint)
    with TestClient(create_app(settings)) as c:
        _map(c)
        _map(c, "graph", index_kind="hnsw")
        for s in range(6):
            _add(c, s, x=s)
            _add(c, s, x=s, name="graph")
        before = [_query(c, synthetic_scan(s), k=3).json()["hits"] for s in range(6)]
    with TestClient(create_app(settings)) as c:
        after = [_query(c, synthetic_scan(s), k=3).json()["hits"] for s in range(6)]
        assert c.get("/v1/maps/graph").json()["stats"]["keyframes"] == 6
        assert _query(c, synthetic_scan(4), name="graph", k=1).json()["hits"][0]["timestamp"] == 0.0
    for b, a in zip(before, after, strict=True):
        assert [h["keyframe_id"] for h in b] == [h["keyframe_id"] for h in a]
        assert [h["similarity"] for h in b] == pytest.approx([h["similarity"] for h in a])


def test_recomputed_features_give_the_same_answers_in_less_space(client):
    _map(client, "stored")
    _map(client, "lean", store_column_features=False)
    for s in range(4):
        _add(client, s, x=s, name="stored")
        _add(client, s, x=s, name="lean")
    q = rotate_z(synthetic_scan(2), 45.0)
    # rerank=False: the column-feature yaw is what differs between the two maps
    a = _query(client, q, name="stored", k=4, rerank=False).json()["hits"]
    b = _query(client, q, name="lean", k=4, rerank=False).json()["hits"]
    assert [h["timestamp"] for h in a] == [h["timestamp"] for h in b]
    # float16 storage vs exact recomputation: the yaw agrees to a small fraction of a column
    assert [h["yaw_deg"] for h in a] == pytest.approx([h["yaw_deg"] for h in b], abs=0.5)
    stats = {n: client.get(f"/v1/maps/{n}").json() for n in ("stored", "lean")}
    assert stats["lean"]["store_column_features"] is False
    assert stats["lean"]["stats"]["bytes"] < stats["stored"]["stats"]["bytes"]
    archive = client.get("/v1/maps/lean/snapshot").content
    r = client.post("/v1/maps/import", params={"name": "lean-copy"}, content=archive)
    assert r.status_code == 201 and r.json()["store_column_features"] is False
    c = _query(client, q, name="lean-copy", k=4, rerank=False).json()["hits"]
    assert [h["yaw_deg"] for h in c] == pytest.approx([h["yaw_deg"] for h in b], abs=1e-6)
    assert client.post("/v1/maps/lean/reembed").json()["reembedded"] == 4
