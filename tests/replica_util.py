"""Service replicas on one PostgreSQL database: real uvicorn servers on loopback ports, each forked from a
launcher of its own (tests/forking_server.py) so a SIGKILL kills a real server and a restart costs a fork."""

from __future__ import annotations

import json
import time
from pathlib import Path

import httpx
import numpy as np

from tests.forking_server import POLL_S, ForkedServer
from tests.service_util import synthetic_scan

SCAN_POINTS = 600
# Followers read the log every 0.2 s without a notification, so a test that must rely on the catch-up
# (a notification missed) still finishes in well under a second.
FEED_ENV = {"CCTNET_FEED_POLL_S": "0.2", "CCTNET_FEED_STALE_S": "5"}


class Replica(ForkedServer):
    """One service replica on ``database_url`` (its data folder is unused with PostgreSQL)."""

    def __init__(self, root: Path, name: str, model: Path, database_url: str) -> None:
        super().__init__(root, name, model, {**FEED_ENV, "CCTNET_DATABASE_URL": database_url,
                                             "CCTNET_TORCH_THREADS": "1"})


def scan_bytes(seed: int) -> bytes:
    return np.ascontiguousarray(synthetic_scan(seed, SCAN_POINTS), dtype="<f4").tobytes()


def add_keyframe(c: httpx.Client, map_name: str, seed: int, **meta: object) -> httpx.Response:
    body = {"pose": {"position": [float(seed), 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]},
            "timestamp": float(seed), "session_id": "s", "metadata": {"seed": seed, **meta}}
    return c.post(f"/v1/maps/{map_name}/keyframes", files={"scan": ("s.bin", scan_bytes(seed))},
                  data={"meta": json.dumps(body)})


def indexed_ids(c: httpx.Client, map_name: str, seed: int = 0, k: int = 100) -> set[int] | None:
    """The keyframe ids the replica's index holds (a query for all of them, no filters); None on 404."""
    meta = {"k": k, "rerank": False, "min_separation_m": 0.0}
    r = c.post(f"/v1/maps/{map_name}/query", files={"scan": ("q.bin", scan_bytes(seed))},
               data={"meta": json.dumps(meta)})
    if r.status_code == 404:
        return None
    assert r.status_code == 200, r.text
    return {h["keyframe_id"] for h in r.json()["hits"]}


def top_hit(c: httpx.Client, map_name: str, seed: int) -> int | None:
    meta = {"k": 1, "rerank": False, "min_separation_m": 0.0}
    r = c.post(f"/v1/maps/{map_name}/query", files={"scan": ("q.bin", scan_bytes(seed))},
               data={"meta": json.dumps(meta)})
    assert r.status_code == 200, r.text
    hits = r.json()["hits"]
    return hits[0]["keyframe_id"] if hits else None


def stored_ids(c: httpx.Client, map_name: str) -> set[int]:
    ids: set[int] = set()
    cursor = None
    while True:
        params = {"limit": 500, **({"cursor": cursor} if cursor else {})}
        r = c.get(f"/v1/maps/{map_name}/keyframes", params=params)
        assert r.status_code == 200, r.text
        body = r.json()
        ids |= {k["id"] for k in body["items"]}
        cursor = body["next_cursor"]
        if cursor is None:
            return ids


def eventually(check, timeout_s: float = 15.0, what: str = "condition"):  # noqa: ANN001, ANN201
    """Poll ``check()`` until it returns a truthy value (returned) or the deadline passes (AssertionError
    with the last value). A deadline for liveness only: how fast is measured in bench/replicas.py."""
    deadline = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(POLL_S)
    raise AssertionError(f"{what} did not happen within {timeout_s} s (last: {value!r})")
