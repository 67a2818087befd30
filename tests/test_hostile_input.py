"""Hostile input against a real server: every case of tests/hostile_corpus.py gets a 4xx with a JSON error,
the server stays up after each, and its resident memory stays bounded over the whole corpus."""

from __future__ import annotations

import json
import socket
import time
from urllib.parse import urlsplit

import httpx
import numpy as np
import pytest

from service.config import Settings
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
KEYS: dict[str, str] = {}  # role -> key of the module's server


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    env = {f"CCTNET_{k.upper()}": str(v) for k, v in LIMITS.items()}
    svc, keys = keyed_service(tmp_path_factory.mktemp("hostile"), extra_env=env)
    KEYS.update(keys)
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


def _answer(sock: socket.socket) -> tuple[bytes, dict]:
    """The status line and JSON body of the one answer on ``sock`` (the server closes after it)."""
    data = b""
    while chunk := sock.recv(65536):
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return head.split(b"\r\n", 1)[0], json.loads(body)


def test_headers_past_the_limit_get_431_json_however_tcp_cuts_them(server):
    """Headers over max_header_bytes sent in small pieces are refused by h11 before they are complete; the
    answer is the same 431 in the API's error shape that the request guard gives a complete block."""
    svc, client = server
    limit = Settings().max_header_bytes  # the server runs with the default
    piece = 1024
    # a header block never finished, sent in pieces until just past the limit, then nothing more: the server
    # has read every byte sent when it answers, so it closes cleanly (no reset that could drop the answer)
    head = b"GET /v1/maps HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"p" * (limit + piece)
    with _connect(svc.url) as sock:
        for start in range(0, len(head), piece):
            sock.sendall(head[start:start + piece])
            time.sleep(0.002)
        status, body = _answer(sock)
    assert b" 431 " in status and body["code"] == "headers_too_large", (status, body)
    with _connect(svc.url) as sock:
        sock.sendall(b"NOT HTTP AT ALL\r\n\r\n")
        status, body = _answer(sock)
    assert b" 400 " in status and body["code"] == "bad_http_request", (status, body)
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


def _connect(url: str) -> socket.socket:
    parts = urlsplit(url)
    return socket.create_connection((parts.hostname, parts.port), timeout=TIMEOUT_S)


def _status(sock: socket.socket) -> bytes:
    return sock.recv(4096).split(b"\r\n", 1)[0]


HUNDRED_MIB = 100 << 20
SENT_BODY = 64 << 10  # what the client sends of a body it declares far larger


@pytest.mark.parametrize("path", ["/v1/maps", "/v1/keys"])
def test_a_100_mib_body_is_answered_from_its_headers(server, path):
    """No key, a read key, an admin key: 401, 403, 413 with 64 KiB of a declared 100 MiB sent, so the
    server answered without waiting for (or reading) the rest."""
    svc, client = server
    for key, want in ((b"", b" 401 "), (b"cct_" + b"x" * 43, b" 401 "), (KEYS["read"].encode(), b" 403 "),
                      (KEYS["admin"].encode(), b" 413 ")):
        head = (f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                f"Content-Length: {HUNDRED_MIB}\r\n").encode() + b"X-API-Key: " + key + b"\r\n\r\n"
        with _connect(svc.url) as s:
            s.sendall(head + b"{" * SENT_BODY)
            status = _status(s)
        assert want in status, (path, key[:8], status)
    assert client.get("/healthz").status_code == 200


def test_a_chunked_body_is_cut_off_at_the_limit(server):
    """No Content-Length: the guard counts the body as it streams and answers 413 at the limit."""
    svc, client = server
    key = client.headers[KEY_HEADER].encode()
    chunk = 64 << 10
    head = (b"POST /v1/maps HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Transfer-Encoding: chunked\r\nX-API-Key: " + key + b"\r\n\r\n")
    with _connect(svc.url) as s:
        s.sendall(head)
        for _ in range(LIMITS["max_body_bytes"] // chunk + 1):
            s.sendall(f"{chunk:x}\r\n".encode() + b" " * chunk + b"\r\n")
        status = _status(s)
    assert b" 413 " in status, status
    assert client.get("/healthz").status_code == 200


def test_a_client_dripping_its_headers_is_disconnected(server):
    """Slowloris: a header line every half second never completes a request. The server closes the
    connection once header_timeout_s (2 s here) has passed; without the deadline it would wait for ever
    (the drip runs for up to TIMEOUT_S)."""
    svc, client = server
    closed = False
    with _connect(svc.url) as s:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        s.settimeout(0.5)
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline and not closed:
            try:
                s.sendall(b"X-Drip: 1\r\n")
                closed = s.recv(1024) == b""
            except TimeoutError:
                continue
            except (ConnectionResetError, BrokenPipeError):
                closed = True
    assert closed
    assert client.get("/healthz").status_code == 200


def test_a_stalled_body_gets_408(server):
    """Headers complete, 10 of 1000 body bytes, then nothing: 408 once body_timeout_s (4 s) has passed."""
    svc, client = server
    key = client.headers[KEY_HEADER].encode()
    head = (b"POST /v1/maps/" + MAP.encode() + b"/keyframes HTTP/1.1\r\nHost: x\r\nX-API-Key: " + key
            + b"\r\nContent-Type: application/octet-stream\r\nContent-Length: 1000\r\n\r\n")
    with _connect(svc.url) as s:
        s.sendall(head + b"\0" * 10)
        status = _status(s)
    assert b" 408 " in status, status
    assert client.get("/healthz").status_code == 200


def test_a_client_gone_mid_upload_is_logged_in_one_line(server):
    svc, client = server
    key = client.headers[KEY_HEADER].encode()
    head = (b"POST /v1/maps/" + MAP.encode() + b"/keyframes HTTP/1.1\r\nHost: x\r\nX-API-Key: " + key
            + b"\r\nContent-Type: application/octet-stream\r\nContent-Length: 500000\r\n\r\n")
    with _connect(svc.url) as s:
        s.sendall(head + b"\0" * 1000)
    deadline = time.monotonic() + TIMEOUT_S
    while "client went away" not in svc.log_tail(1 << 20) and time.monotonic() < deadline:
        time.sleep(0.2)
    log = svc.log_tail(1 << 20)
    assert log.count("client went away after") == 1, log[-3000:]
    assert "Traceback" not in log, log[-3000:]
    assert client.get("/healthz").status_code == 200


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
