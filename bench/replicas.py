"""Replicas on one PostgreSQL database: how soon a write acknowledged by replica A is in replica B's index,
and query throughput with one replica and with two, measured in the same run; plus the figures of the
capacity model (docs/scaling.md): CPU seconds per request, index memory per keyframe, database bytes per
keyframe.

Usage::

    python -m bench.replicas                                   # bench/results/replicas.json
    python -m bench.replicas --profile fast --out bench/results/replicas_fast.json

The script creates a database of its own on that server (dropped at the end), starts two services on it
(``service.process``, the shipped model, one torch thread each, auth off on loopback) and builds a map of
``--keyframes`` simulated 64-beam scans through A.

* Visibility: ``--writes`` keyframes are posted to A one at a time; from the moment A answers 201, B's
  ``feed_sequence`` (``GET /readyz``; the follower advances it after it has put the change into B's index,
  service/feed.py) is polled until it passes the write. p50/p95 of that delay; it includes up to one probe
  round trip (reported) and the polling period (``POLL_S``). CPU per write on A and on B, from /proc.
* Throughput: ``--clients`` robots post queries back to back for ``--duration`` seconds, first all to A
  (B idle), then spread round-robin over A and B, alternating for ``--rounds`` rounds; requests/s of each,
  the ratio, and the CPU seconds the servers spent (``/proc/PID/stat``) per request.
* Memory: a ``MapIndex`` of ``--index-keyframes`` entries of the model's descriptor size is built in this
  process and its RSS growth measured (the replica's per-keyframe index cost; the model and the
  process's fixed cost come from the replica's RSS).
* Database: ``pg_total_relation_size`` of keyframes and of the change log over their row counts, and the
  rate of single-keyframe transactions (rows of the measured size) ``--store-writers`` threads of this
  process get straight into the store (every one takes the change log's commit-order lock).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, rss_mib, sim_scans, sim_spec, write_result

DEFAULT_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/postgres"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "model" / "weights" / "cctnet.pt"
MAP_NAME = "bench"
POLL_S = 0.002
VISIBLE_TIMEOUT_S = 10.0
INSERT_CHUNK = 8
QUERY_K = 5
DEFAULT_SCANS = 24
CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def _db_url(admin_url: str, name: str) -> str:
    return f"{admin_url.rpartition('/')[0]}/{name}"


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / CLOCK_TICKS


def rss_of(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def feed_position(probe: Any) -> int:
    """The last change B has applied to its indexes (``GET /readyz``, the cheapest route)."""
    return int(probe.get("/readyz").json()["feed_sequence"])


def visibility(url_a: str, url_b: str, scans: list[np.ndarray],
               writes: int) -> tuple[list[float], list[float]]:
    """Milliseconds from A's 201 until B has applied the write to its index, one write at a time (nothing
    else writes, so the write is the change after B's position before it), and the round trip of one probe
    of B (the resolution: a delay is measured up to the answer of the first probe that sees the write)."""
    import httpx

    from service.client import Client

    delays, probes = [], []
    with Client(url_a) as a, httpx.Client(base_url=url_b, timeout=10.0) as b:
        for i in range(writes):
            t0 = time.perf_counter()
            before = feed_position(b)
            probes.append((time.perf_counter() - t0) * 1e3)
            a.add_keyframe(MAP_NAME, np.eye(4), scans[i % len(scans)], timestamp=10_000.0 + i,
                           session_id="visibility")
            acked = time.perf_counter()
            deadline = acked + VISIBLE_TIMEOUT_S
            while feed_position(b) <= before:
                if time.perf_counter() > deadline:
                    raise RuntimeError(f"write {i} not visible on B within {VISIBLE_TIMEOUT_S} s")
                time.sleep(POLL_S)
            delays.append((time.perf_counter() - acked) * 1e3)
    return delays, probes


async def _load(urls: list[str], scans: list[np.ndarray], clients: int, duration_s: float) -> dict[str, Any]:
    from service.client import AsyncClient

    done = 0
    errors: list[str] = []
    sessions = [AsyncClient(u) for u in urls]

    async def robot(rid: int, t_end: float) -> None:
        nonlocal done
        client = sessions[rid % len(sessions)]
        j = 0
        while time.perf_counter() < t_end:
            try:
                await client.query(MAP_NAME, scans[(rid * 7 + j) % len(scans)], k=QUERY_K)
                done += 1
            except Exception as exc:  # noqa: BLE001 - counted and reported, the load goes on
                errors.append(f"{type(exc).__name__}: {exc}"[:200])
            j += 1

    try:
        for s in sessions:
            await s.__aenter__()
        await asyncio.gather(*(sessions[i % len(sessions)].query(MAP_NAME, scans[i], k=QUERY_K)
                               for i in range(clients)))  # warm-up, untimed
        t0 = time.perf_counter()
        await asyncio.gather(*(robot(r, t0 + duration_s) for r in range(clients)))
        elapsed = time.perf_counter() - t0
    finally:
        for s in sessions:
            await s.__aexit__(None, None, None)
    return {"requests": done, "elapsed_s": elapsed, "rps": done / elapsed, "errors": len(errors),
            "first_errors": errors[:3]}


def throughput(services: list[Any], scans: list[np.ndarray], clients: int, duration_s: float,
               rounds: int) -> dict[str, Any]:
    """Alternating runs: every client to A, then clients spread over A and B; CPU per request of each."""
    runs: dict[str, list[dict[str, Any]]] = {"one": [], "two": []}
    for _ in range(rounds):
        for mode, targets in (("one", services[:1]), ("two", services)):
            cpu0 = sum(cpu_seconds(s.pid) for s in services)
            res = asyncio.run(_load([s.url for s in targets], scans, clients, duration_s))
            res["server_cpu_s"] = sum(cpu_seconds(s.pid) for s in services) - cpu0
            res["cpu_ms_per_request"] = 1e3 * res["server_cpu_s"] / max(res["requests"], 1)
            runs[mode].append(res)
    summary = {}
    for mode, rs in runs.items():
        summary[mode] = {"rps": float(np.mean([r["rps"] for r in rs])),
                         "cpu_ms_per_request": float(np.mean([r["cpu_ms_per_request"] for r in rs])),
                         "errors": sum(r["errors"] for r in rs), "runs": rs}
    summary["two_over_one"] = summary["two"]["rps"] / summary["one"]["rps"]
    return summary


def index_memory(dim: int, count: int, rings: int) -> dict[str, float]:
    """RSS growth of one flat MapIndex holding ``count`` random unit descriptors with ring keys."""
    from service.index import Entry, MapIndex

    rng = np.random.default_rng(0)
    index = MapIndex(dim, "flat")
    before = rss_mib()
    chunk = 10_000
    for start in range(0, count, chunk):
        n = min(chunk, count - start)
        vecs = rng.normal(size=(n, dim)).astype(np.float32)
        vecs /= np.linalg.norm(vecs, axis=1, keepdims=True)
        index.add(Entry(start + i, vecs[i], rng.normal(size=3), float(start + i), "s",
                        rng.random(rings).astype(np.float32), np.eye(2)) for i in range(n))
    grown = rss_mib() - before
    return {"keyframes": count, "descriptor_dim": dim, "ring_key_width": rings, "rss_growth_mib": grown,
            "bytes_per_keyframe": grown * 1024 * 1024 / count}


def database_sizes(url: str) -> dict[str, float]:
    import psycopg

    with psycopg.connect(url) as conn:
        kf_rows = conn.execute("SELECT COUNT(*) FROM keyframes").fetchone()[0]
        kf_bytes = conn.execute("SELECT pg_total_relation_size('keyframes')").fetchone()[0]
        ch_rows = conn.execute("SELECT COUNT(*) FROM changes").fetchone()[0]
        ch_bytes = conn.execute("SELECT pg_total_relation_size('changes')").fetchone()[0]
        stored = conn.execute(
            "SELECT AVG(octet_length(descriptor)), AVG(octet_length(column_features)), "
            "AVG(COALESCE(octet_length(range_image), 0)), AVG(octet_length(ring_key)) FROM keyframes"
        ).fetchone()
    return {"keyframes": kf_rows, "keyframes_total_bytes": kf_bytes, "bytes_per_keyframe": kf_bytes / kf_rows,
            "changes": ch_rows, "bytes_per_change": ch_bytes / max(ch_rows, 1),
            "mean_descriptor_bytes": float(stored[0]), "mean_column_features_bytes": float(stored[1]),
            "mean_range_image_bytes": float(stored[2]), "mean_ring_key_bytes": float(stored[3] or 0)}


def store_write_rate(url: str, db: dict[str, float], dim: int, writers: int,
                     seconds: float) -> dict[str, Any]:
    """Single-keyframe transactions per second straight into the PostgreSQL store from ``writers`` threads
    of this process, rows of the measured mean blob sizes (random bytes: the blobs are compressed already)."""
    from service.store.base import NewKeyframe
    from service.store.postgres import PostgresMapStore

    store = PostgresMapStore(url, max_connections=writers)
    m = store.create_map("writes", sim_spec().to_dict(), "flat", "", True, "bench")
    rng = np.random.default_rng(0)
    frame = NewKeyframe(pose=np.eye(4), timestamp=0.0, robot_id="r", session_id="s", tags=[], metadata={},
                        descriptor=rng.normal(size=dim).astype(np.float32),
                        column_features=rng.bytes(int(db["mean_column_features_bytes"])),
                        range_image=rng.bytes(int(db["mean_range_image_bytes"])), model_checksum="bench",
                        ring_key=np.zeros(int(db["mean_ring_key_bytes"]) // 4, np.float32))
    latencies: list[float] = []
    lock = threading.Lock()
    t_end = time.perf_counter() + seconds

    def write() -> None:
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            store.add_keyframes(m.id, [frame])
            with lock:
                latencies.append((time.perf_counter() - t0) * 1e3)

    t0 = time.perf_counter()
    threads = [threading.Thread(target=write) for _ in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - t0
    store.close()
    return {"writers": writers, "writes": len(latencies), "writes_per_s": len(latencies) / elapsed,
            "p50_ms": float(np.percentile(latencies, 50)), "p95_ms": float(np.percentile(latencies, 95))}


def build_map(url: str, scans: list[np.ndarray], keyframes: int, geometry: dict[str, Any]) -> None:
    from service.client import Client

    with Client(url) as c:
        c.create_map(MAP_NAME, geometry=geometry, index_kind="flat")
        for start in range(0, keyframes, INSERT_CHUNK):
            n = min(INSERT_CHUNK, keyframes - start)
            c.add_keyframes(MAP_NAME, [{"points": scans[(start + i) % len(scans)], "pose": np.eye(4),
                                        "timestamp": float(start + i), "session_id": "build"}
                                       for i in range(n)])


def run(admin_url: str = DEFAULT_ADMIN_URL, checkpoint: Path = DEFAULT_CHECKPOINT, keyframes: int = 64,
        scans: list[np.ndarray] | None = None, geometry: dict[str, Any] | None = None, writes: int = 40,
        clients: int = 8, duration_s: float = 15.0, rounds: int = 2, index_keyframes: int = 100_000,
        store_writers: int = 8, store_seconds: float = 10.0, profile: str = "default",
        out: Path | None = None) -> dict[str, Any]:
    """The whole measurement (see the module docstring); writes and returns the result document."""
    import psycopg
    from psycopg import sql

    from model.checkpoint import load_model
    from model.recognition.candidates import ring_keys_of
    from service.process import ServiceProcess

    model = load_model(checkpoint)
    dim = int(model.config.descriptor_dim)
    scans = scans if scans is not None else sim_scans(DEFAULT_SCANS)
    geometry = geometry if geometry is not None else sim_spec().to_dict()
    name = f"cctnet_bench_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(admin_url, autocommit=True) as admin:
        admin.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
    url = _db_url(admin_url, name)
    env = {"CCTNET_DATABASE_URL": url, "CCTNET_TORCH_THREADS": "1", "CCTNET_RECOGNIZER_PROFILE": profile}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            services = [ServiceProcess(Path(tmp) / n, checkpoint, extra_env=env) for n in ("a", "b")]
            starters = [threading.Thread(target=s.start) for s in services]
            for t in starters:
                t.start()
            for t in starters:
                t.join()
            try:
                if any(s.pid is None for s in services):
                    logs = "\n".join(s.log_tail() for s in services)
                    raise RuntimeError(f"a replica did not start:\n{logs}")
                rss_start = [rss_of(s.pid) for s in services]
                build_map(services[0].url, scans, keyframes, geometry)
                cpu0 = [cpu_seconds(s.pid) for s in services]
                delays, probes = visibility(services[0].url, services[1].url, scans, writes)
                write_cpu_ms = [1e3 * (cpu_seconds(s.pid) - c) / writes
                                for s, c in zip(services, cpu0, strict=True)]
                tput = throughput(services, scans, clients, duration_s, rounds) if duration_s > 0 else None
                rss_end = [rss_of(s.pid) for s in services]
            finally:
                for s in services:
                    s.stop()
        db = database_sizes(url)
        store = store_write_rate(url, db, dim, store_writers, store_seconds)
    finally:
        with psycopg.connect(admin_url, autocommit=True) as admin:
            admin.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))
    rings = int(ring_keys_of(np.ones((1, *model.spec.shape), np.float32), model.spec).shape[1])
    memory = index_memory(dim, index_keyframes, rings)
    d = np.asarray(delays)
    visible = {"writes": len(delays), "p50_ms": float(np.percentile(d, 50)),
               "p95_ms": float(np.percentile(d, 95)), "max_ms": float(d.max()), "poll_ms": POLL_S * 1e3,
               "probe_round_trip_p50_ms": float(np.median(probes)),
               # CPU per single-keyframe write: on A (decode, encode, ring key, insert) and on B (following
               # it; both include serving the probes of the measurement)
               "cpu_ms_per_write_a": write_cpu_ms[0], "cpu_ms_per_write_b": write_cpu_ms[1]}
    payload = {"checkpoint": str(checkpoint), "profile": profile, "keyframes": keyframes, "clients": clients,
               "duration_s": duration_s, "rounds": rounds, "visibility": visible, "throughput": tput,
               "replica_rss_mib": {"start": rss_start, "end": rss_end}, "index_memory": memory,
               "database": db, "store_writes": store}
    path = write_result("replicas", payload, out)
    return {**payload, "path": str(path)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--admin-url", default=DEFAULT_ADMIN_URL)
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--keyframes", type=int, default=64, help="keyframes of the map queried")
    parser.add_argument("--scans", type=int, default=DEFAULT_SCANS, help="distinct simulated scans")
    parser.add_argument("--writes", type=int, default=40, help="visibility samples")
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--duration", type=float, default=15.0,
                        help="seconds per throughput run; 0 = no throughput runs")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--index-keyframes", type=int, default=100_000)
    parser.add_argument("--store-writers", type=int, default=8, help="threads writing to the store directly")
    parser.add_argument("--store-seconds", type=float, default=10.0)
    parser.add_argument("--profile", default="default", help="the replicas' CCTNET_RECOGNIZER_PROFILE")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    doc = run(args.admin_url, args.checkpoint, args.keyframes, sim_scans(args.scans), None, args.writes,
              args.clients, args.duration, args.rounds, args.index_keyframes, args.store_writers,
              args.store_seconds, args.profile, args.out)
    visible, tput, memory, db = doc["visibility"], doc["throughput"], doc["index_memory"], doc["database"]
    rows = [{"measure": "A write -> B index p50 ms", "value": visible["p50_ms"]},
            {"measure": "A write -> B index p95 ms", "value": visible["p95_ms"]},
            {"measure": "one probe of B, p50 ms", "value": visible["probe_round_trip_p50_ms"]},
            {"measure": "CPU ms per write on A", "value": visible["cpu_ms_per_write_a"]},
            {"measure": "CPU ms per write on B (following)", "value": visible["cpu_ms_per_write_b"]}]
    if tput is not None:
        rows += [{"measure": "queries/s, one replica", "value": tput["one"]["rps"]},
                 {"measure": "queries/s, two replicas", "value": tput["two"]["rps"]},
                 {"measure": "two / one", "value": tput["two_over_one"]},
                 {"measure": "server CPU ms per query (one)", "value": tput["one"]["cpu_ms_per_request"]}]
    writes = doc["store_writes"]
    rows += [{"measure": "index bytes per keyframe", "value": memory["bytes_per_keyframe"]},
             {"measure": "database bytes per keyframe", "value": db["bytes_per_keyframe"]},
             {"measure": f"store writes/s ({writes['writers']} threads)", "value": writes["writes_per_s"]}]
    print(format_table(rows))
    print(f"wrote {doc['path']}")


if __name__ == "__main__":
    main()
