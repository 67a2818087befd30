"""service.client: no torch, the exception tree, typed results, request shapes (MockTransport, no server)."""

import json
import subprocess
import sys

import httpx
import numpy as np
import pytest

from service import client as cc


def test_client_imports_no_torch_and_no_server_code():
    code = (
        "import sys, service.client; "
        "bad = [m for m in ('torch', 'fastapi', 'faiss', 'service.app') if m in sys.modules]; print(bad)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_public_surface_is_pinned():
    assert set(cc.__all__) == {
        "ApiError",
        "AsyncClient",
        "BadRequest",
        "CCTNetError",
        "Client",
        "Conflict",
        "Descriptor",
        "Forbidden",
        "Hit",
        "Keyframe",
        "MapInfo",
        "NotFound",
        "QueryResult",
        "ServerError",
        "TransportError",
        "Unauthorized",
    }
    for sub in (cc.BadRequest, cc.Unauthorized, cc.Forbidden, cc.NotFound, cc.Conflict, cc.ServerError):
        assert issubclass(sub, cc.ApiError) and issubclass(sub, cc.CCTNetError)
    assert issubclass(cc.TransportError, cc.CCTNetError)


@pytest.mark.parametrize(
    ("status", "cls"),
    [
        (400, cc.BadRequest),
        (413, cc.BadRequest),
        (422, cc.BadRequest),
        (401, cc.Unauthorized),
        (403, cc.Forbidden),
        (404, cc.NotFound),
        (409, cc.Conflict),
        (500, cc.ServerError),
        (503, cc.ServerError),
    ],
)
def test_error_statuses_map_to_exceptions(status, cls):
    def handler(request):
        return httpx.Response(status, json={"code": "some_code", "detail": "why"})

    with cc.Client("http://x", transport=httpx.MockTransport(handler)) as c, pytest.raises(cls) as info:
        c.get_map("town")
    assert (info.value.status, info.value.code, info.value.detail) == (status, "some_code", "why")


def test_non_json_error_and_transport_error():
    with cc.Client(
        "http://x", transport=httpx.MockTransport(lambda r: httpx.Response(502, text="<html>"))
    ) as c, pytest.raises(cc.ServerError) as info:
        c.get_map("town")
    assert info.value.code == "http_error"

    def boom(request):
        raise httpx.ConnectError("refused", request=request)

    with cc.Client("http://x", transport=httpx.MockTransport(boom)) as c, pytest.raises(cc.TransportError):
        c.health()


HIT = {
    "keyframe_id": 7,
    "similarity": 0.9,
    "overlap_estimate": 0.9,
    "yaw_deg": 12.0,
    "yaw_score": 0.8,
    "pose": {"matrix": np.eye(4).tolist(), "position": [0, 0, 0], "yaw_deg": 0.0},
    "timestamp": 1.0,
    "robot_id": "r",
    "session_id": "s",
    "tags": [],
    "metadata": {"a": 1},
}


def test_query_sends_kitti_bytes_and_meta_and_parses_hits():
    seen = {}

    def handler(request):
        seen["key"] = request.headers.get("X-API-Key")
        seen["body"] = request.read()
        seen["ctype"] = request.headers["content-type"]
        return httpx.Response(200, json={"map": "town", "hits": [HIT], "ranking": "range_alignment",
                                         "timings": {"total_ms": 1.0, "rerank_ms": 0.5}})

    pts = np.arange(12, dtype=np.float32).reshape(4, 3)
    with cc.Client("http://x", api_key="k1", transport=httpx.MockTransport(handler)) as c:
        res = c.query("town", pts, k=3, filters={"min_similarity": 0.5})
    assert seen["key"] == "k1" and seen["ctype"].startswith("multipart/form-data")
    expected = np.concatenate([pts, np.zeros((4, 1), np.float32)], axis=1).astype("<f4").tobytes()
    assert expected in seen["body"]
    assert json.dumps({"k": 3, "filters": {"min_similarity": 0.5}, "rerank": True}).encode() in seen["body"]
    hit = res.hits[0]
    assert isinstance(hit, cc.Hit) and hit.keyframe_id == 7 and hit.metadata == {"a": 1}
    assert hit.pose.matrix.shape == (4, 4)
    assert res.ranking == "range_alignment" and res.timings["rerank_ms"] == 0.5


def test_rerank_option_and_ranking_of_query_and_localize():
    metas = []

    def handler(request):
        body = request.read().decode("latin-1")
        metas.append(json.loads(body.split('name="meta"\r\n\r\n', 1)[1].split("\r\n", 1)[0]))
        ranking = "range_alignment" if metas[-1]["rerank"] else "descriptor"
        return httpx.Response(200, json={"map": "town", "hits": [HIT], "ranking": ranking,
                                         "timings": {"total_ms": 1.0}})

    pts = np.zeros((4, 3), np.float32)
    with cc.Client("http://x", transport=httpx.MockTransport(handler)) as c:
        assert c.query("town", pts, rerank=False).ranking == "descriptor"
        assert c.localize("town", np.eye(4), pts).ranking == "range_alignment"
        assert c.localize("town", np.eye(4), pts, rerank=False, add=False).ranking == "descriptor"
    assert [m["rerank"] for m in metas] == [False, True, False]
    # a service from before re-ranking sends no ranking: its hits are in descriptor order
    legacy = cc.QueryResult.parse({"map": "town", "hits": [HIT], "timings": {"total_ms": 1.0}})
    assert legacy.ranking == "descriptor"
    with pytest.raises(ValueError):
        cc.QueryResult.parse({"map": "town", "hits": [], "ranking": "magic", "timings": {}})


def test_scan_argument_checks():
    with cc.Client("http://x", transport=httpx.MockTransport(lambda r: httpx.Response(200))) as c:
        with pytest.raises(ValueError):
            c.query("town")
        with pytest.raises(ValueError):
            c.query("town", np.zeros((3, 5)))
