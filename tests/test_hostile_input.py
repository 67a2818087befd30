"""Hostile input against a real server: every case of tests/hostile_corpus.py gets a 4xx with a JSON error,
the server stays up after each, and its resident memory stays bounded over the whole corpus."""

from __future__ import annotations

import json
import socket
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

from tests.hostile_corpus import LIMITS, MAP, build_corpus
from tests.reliability_util import KEY_HEADER, create_map, keyed_service, keyframe_form, rss_kib
from tests.service_util import pose_at, synthetic_scan

pytestmark = pytest.mark.e2e

CORPUS = build_corpus()
MIN_CASES = 30
# Growth of the server's RSS over the whole corpus. The largest legitimate transient is a few MiB (1 MiB
# bodies, a 3 MiB unpacked snapshot member); glibc keeps some freed arenas, so allow a margin, but far
# less than any of the absurd claimed sizes (TiB) would take.
RSS_GROWTH_LIMIT_KIB = 48 * 1024
TIMEOUT_S = 60.0
HUGE_HEADER_BYTES = 1 << 20
SEEN: dict[str, int] = {}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    env = {f"CCTNET_{k.upper()}": str(v) for k, v in LIMITS.items()}
    svc, keys = keyed_service(tmp_path_factory.mktemp("hostile"), extra_env=env)
    with svc, httpx.Client(base_url=svc.url, timeout=TIMEOUT_S, headers={KEY_HEADER: keys["admin"]}) as c:
        create_map(c, MAP, keys["admin"])
        files, data = keyframe_form(7)
        assert c.post(f"/v1/maps/{MAP}/keyframes", files=files, data=data).status_code == 201
        files, data = keyframe_form(7)
        assert c.post(f"/v1/maps/{MAP}/query", files=files, data={"meta": "{}"}).status_code == 200  # warm
        SEEN["rss_before"] = rss_kib(svc.pid)
        yield svc, c


def test_the_corpus_is_big_enough():
    assert len(CORPUS) >= MIN_CASES


@pytest.mark.parametrize("case", CORPUS, ids=[c.name for c in CORPUS])
def test_hostile_request_gets_4xx(server, case):
    svc, client = server
    r = client.request(case.method, case.path, **case.request)
    SEEN[case.name] = r.status_code
    assert r.status_code in case.status, (r.status_code, r.text[:500])
    body = r.json()
    assert set(body) == {"code", "detail"} and isinstance(body["detail"], str)
    if case.code is not None:
        assert body["code"] == case.code, body
    assert client.get("/healthz").status_code == 200


def _raw_http(url: str, head: bytes, body: bytes = b"") -> bytes:
    """Send bytes no well-behaved client would, return the status line."""
    parts = urlsplit(url)
    with socket.create_connection((parts.hostname, parts.port), timeout=TIMEOUT_S) as s:
        s.sendall(head + body)
        return s.recv(4096).split(b"\r\n", 1)[0]


def test_lying_content_length_is_refused_before_reading(server):
    svc, client = server
    key = client.headers[KEY_HEADER].encode()
    head = (
        b"POST /v1/maps/"
        + MAP.encode()
        + b"/keyframes HTTP/1.1\r\nHost: x\r\nX-API-Key: "
        + key
        + b"\r\nContent-Type: application/octet-stream\r\nContent-Length: 99999999999\r\n\r\n"
    )
    assert b" 413 " in _raw_http(svc.url, head, b"\0" * 64)
    head = b"POST /v1/maps HTTP/1.1\r\nHost: x\r\nX-API-Key: " + key + b"\r\nContent-Length: ten\r\n\r\n"
    status = _raw_http(svc.url, head)
    assert b" 400 " in status, status
    assert client.get("/healthz").status_code == 200


def test_a_megabyte_of_headers_is_cut_off_and_the_server_stays_up(server):
    """h11 refuses a header block this large at the protocol level (it answers 400 or resets the connection,
    depending on how much was sent); the point is that nothing is buffered without bound and the server
    lives on."""
    svc, client = server
    head = b"GET /v1/maps HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"p" * HUGE_HEADER_BYTES + b"\r\n\r\n"
    try:
        status = _raw_http(svc.url, head)
        assert status == b"" or b" 400 " in status or b" 431 " in status, status
    except (ConnectionResetError, BrokenPipeError):
        pass
    assert client.get("/healthz").status_code == 200


def test_scan_with_some_nan_points_is_used_without_them(server):
    """Drivers mark missing returns with NaN: such points are dropped, not an error, and never reach the
    index."""
    svc, client = server
    good = synthetic_scan(11, n=2000)
    mixed = good.copy()
    mixed[::3, :3] = np.nan
    mixed[1::7, 0] = np.inf
    meta = json.dumps({"pose": pose_at(0.0, 0.0)})
    r = client.post(
        f"/v1/maps/{MAP}/keyframes", files={"scan": ("m.bin", mixed.tobytes())}, data={"meta": meta}
    )
    assert r.status_code == 201, r.text
    r = client.post("/v1/descriptors", files={"scan": ("m.bin", mixed.tobytes())}, data={"meta": "{}"})
    assert r.status_code == 200 and np.isfinite(r.json()["descriptor"]).all()
    r = client.post(f"/v1/maps/{MAP}/query", files={"scan": ("m.bin", mixed.tobytes())}, data={"meta": "{}"})
    assert r.status_code == 200 and r.json()["hits"][0]["similarity"] == pytest.approx(1.0, abs=1e-4)


def test_memory_stayed_bounded_over_the_corpus(server):
    svc, client = server
    ran = [c.name for c in CORPUS if c.name in SEEN]
    if len(ran) < len(CORPUS):
        pytest.skip("run the whole module to measure the corpus's memory effect")
    growth = rss_kib(svc.pid) - SEEN["rss_before"]
    assert growth < RSS_GROWTH_LIMIT_KIB, f"RSS grew by {growth} KiB over {len(ran)} hostile requests"
    assert all(400 <= SEEN[n] < 500 for n in ran)
    print(
        f"\nhostile corpus: {len(ran)} cases, 5xx: 0, RSS {SEEN['rss_before']} KiB -> {rss_kib(svc.pid)} KiB"
    )
