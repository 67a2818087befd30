"""Crash safety: SIGKILL the server at random moments while several clients insert, then restart and check.

Per cycle: three writers insert continuously (single multipart inserts, all-or-nothing batches of
``BATCH``, and ``localize?add=true``), the server is killed after a random delay, the SQLite file must pass
``PRAGMA integrity_check`` while it is down, and after the restart:

* every acknowledged keyframe is present exactly once, with the pose and metadata that were sent;
* an unacknowledged insert (in flight at the kill) is wholly present or wholly absent (a batch: all of
  its keyframes or none), never duplicated, and when present it is intact;
* queries answer: an acknowledged scan queried again finds its own keyframe first with similarity ~1.

Servers come from tests/forking_server.py, so a cycle costs a fork and a model load, not a Python start.
"""

from __future__ import annotations

import json
import os
import random
import sqlite3
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.forking_server import ForkedServer
from tests.service_util import TINY_GEOMETRY, make_checkpoint, pose_at, synthetic_scan

pytestmark = pytest.mark.e2e

CYCLES = int(os.environ.get("CCTNET_CRASH_CYCLES", "10"))
KILL_AFTER_S = (0.3, 1.2)  # uniform range of the delay between the first insert and the SIGKILL
BATCH = 3
SCAN_POINTS = 600
MAP = "crash"
REQUEST_TIMEOUT_S = 30.0
PAGE = 500
QUERY_PROBES = 3
TRANSPORT_ERRORS = (httpx.TransportError,)


@dataclass
class Ledger:
    """What the writers sent: acknowledged ids by tag, and the tags whose answer never came."""

    acked: dict[int, str] = field(default_factory=dict)  # keyframe id -> tag
    sent: dict[str, dict] = field(default_factory=dict)  # tag -> what was sent (seed, x, size)
    unacked: set[str] = field(default_factory=set)
    errors: list[str] = field(default_factory=list)  # anything but a transport error, from writer threads
    lock: threading.Lock = field(default_factory=threading.Lock)


def _meta(tag: str, seed: int, x: float, index: int = 0) -> dict:
    return {"pose": pose_at(x, float(index)), "timestamp": float(seed), "session_id": "crash",
            "metadata": {"tag": tag, "index": index, "seed": seed}}


def _scan(seed: int) -> bytes:
    return np.ascontiguousarray(synthetic_scan(seed, SCAN_POINTS), dtype="<f4").tobytes()


def _writer(url: str, kind: str, wid: int, cycle: int, ledger: Ledger, stop: threading.Event) -> None:
    with httpx.Client(base_url=url, timeout=REQUEST_TIMEOUT_S) as c:
        seq = 0
        while not stop.is_set():
            tag = f"c{cycle}-w{wid}-{seq}"
            seed = (cycle * 10 + wid) * 10_000 + seq * BATCH  # every scan of the run is distinct
            x = float(seq)
            size = BATCH if kind == "batch" else 1
            with ledger.lock:
                ledger.sent[tag] = {"seed": seed, "x": x, "size": size}
            try:
                if kind == "batch":
                    meta = {"keyframes": [_meta(tag, seed + i, x, i) for i in range(BATCH)]}
                    files = [("scan", (f"{i}.bin", _scan(seed + i))) for i in range(BATCH)]
                    r = c.post(f"/v1/maps/{MAP}/keyframes/batch", files=files,
                               data={"meta": json.dumps(meta)})
                    ids = [k["id"] for k in r.json()["items"]] if r.status_code == 201 else None
                else:
                    path = f"/v1/maps/{MAP}/keyframes" if kind == "single" else f"/v1/maps/{MAP}/localize"
                    r = c.post(path, files={"scan": ("s.bin", _scan(seed))},
                               data={"meta": json.dumps(_meta(tag, seed, x))})
                    body = r.json() if r.status_code in (200, 201) else None
                    if body is not None:
                        ids = [body["id"] if kind == "single" else body["keyframe"]["id"]]
                    else:
                        ids = None
            except TRANSPORT_ERRORS:
                with ledger.lock:
                    ledger.unacked.add(tag)
                return
            except Exception as exc:  # noqa: BLE001 - a dead writer must fail the cycle, not end silently
                with ledger.lock:
                    ledger.errors.append(f"{kind} writer crashed: {exc!r}")
                return
            if ids is None:
                with ledger.lock:
                    ledger.errors.append(f"{kind} insert refused: {r.status_code} {r.text[:300]}")
                return
            with ledger.lock:
                ledger.acked.update((i, tag) for i in ids)
            seq += 1


def _all_keyframes(c: httpx.Client) -> list[dict]:
    items, cursor = [], None
    while True:
        params = {"limit": PAGE, **({"cursor": cursor} if cursor else {})}
        r = c.get(f"/v1/maps/{MAP}/keyframes", params=params)
        assert r.status_code == 200, r.text
        body = r.json()
        items += body["items"]
        cursor = body["next_cursor"]
        if cursor is None:
            return items


def _verify(c: httpx.Client, ledger: Ledger, rng: random.Random) -> int:
    frames = _all_keyframes(c)
    by_id = {f["id"]: f for f in frames}
    assert len(by_id) == len(frames)
    assert c.get(f"/v1/maps/{MAP}").json()["stats"]["keyframes"] == len(frames)
    by_tag: dict[str, list[dict]] = {}
    for f in frames:
        by_tag.setdefault(f["metadata"]["tag"], []).append(f)
    missing = [i for i in ledger.acked if i not in by_id]
    assert not missing, f"acknowledged keyframes lost after SIGKILL: {missing[:10]}"
    for tag, group in by_tag.items():
        sent = ledger.sent[tag]  # nothing appears that was never sent
        assert tag in ledger.unacked or all(f["id"] in ledger.acked for f in group), tag
        assert len(group) == sent["size"], f"{tag}: {len(group)} of {sent['size']} keyframes (partial/twice)"
        for f in group:
            i = f["metadata"]["index"]
            assert f["metadata"]["seed"] == sent["seed"] + i and f["timestamp"] == float(sent["seed"] + i)
            assert f["pose"]["position"] == [sent["x"], float(i), 0.0]
    for tag in ledger.unacked:
        assert len(by_tag.get(tag, [])) in (0, ledger.sent[tag]["size"])
    probes = rng.sample(sorted(ledger.acked), min(QUERY_PROBES, len(ledger.acked)))
    for kid in probes:
        seed = by_id[kid]["metadata"]["seed"]
        r = c.post(f"/v1/maps/{MAP}/query", files={"scan": ("q.bin", _scan(seed))}, data={"meta": '{"k": 3}'})
        assert r.status_code == 200, r.text
        sims = {h["keyframe_id"]: h["similarity"] for h in r.json()["hits"]}
        # Its own keyframe comes back at the top similarity (~1; a random tiny model may tie another scan).
        assert sims.get(kid) == pytest.approx(1.0, abs=1e-4)
        assert sims[kid] == pytest.approx(max(sims.values()))
    return len(frames)


def _integrity(db: Path) -> str:
    con = sqlite3.connect(db)
    try:
        return con.execute("PRAGMA integrity_check").fetchone()[0]
    finally:
        con.close()


def test_sigkill_during_inserts_loses_nothing_acknowledged(tmp_path):
    rng = random.Random(7)
    server = ForkedServer(tmp_path, "service", make_checkpoint(tmp_path / "tiny.pt"))
    ledger = Ledger()
    kinds = ("single", "batch", "localize")
    counts = []
    try:
        server.start()
        with httpx.Client(base_url=server.url, timeout=REQUEST_TIMEOUT_S) as c:
            assert c.post("/v1/maps", json={"name": MAP, "geometry": TINY_GEOMETRY}).status_code == 201
        for cycle in range(CYCLES):
            stop = threading.Event()
            writers = [threading.Thread(target=_writer, args=(server.url, k, w, cycle, ledger, stop))
                       for w, k in enumerate(kinds)]
            for t in writers:
                t.start()
            time.sleep(rng.uniform(*KILL_AFTER_S))
            server.kill()
            stop.set()
            for t in writers:
                t.join(timeout=REQUEST_TIMEOUT_S)
            assert not ledger.errors and not any(t.is_alive() for t in writers), ledger.errors
            assert _integrity(server.data_dir / "cctnet.sqlite3") == "ok"
            server.start()
            with httpx.Client(base_url=server.url, timeout=REQUEST_TIMEOUT_S) as c:
                counts.append(_verify(c, ledger, rng))
    finally:
        server.close()
    assert len(counts) == CYCLES and counts[-1] >= len(ledger.acked) > 0
    assert counts == sorted(counts)  # nothing acknowledged ever disappears, across all restarts
    print(f"\ncrash safety: {CYCLES} SIGKILL cycles, {len(ledger.acked)} acknowledged keyframes kept, "
          f"{len(ledger.unacked)} inserts in flight at a kill, {counts[-1]} keyframes at the end")
