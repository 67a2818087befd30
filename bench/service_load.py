"""Service throughput: a real uvicorn process, 1 / 4 / 16 simulated robots posting 64-beam scans as KITTI
.bin bytes to ``POST /v1/maps/{map}/query``, with and without micro-batching, against the raw model
throughput measured in the same run.

Usage::

    python -m bench.service_load --clients 1 4 16 --duration 30

The script first measures, in this process, the raw cost of one scan (projection + ``LoadedModel.encode``)
at batch 1 and at each batch size micro-batching can reach (``min(clients, max batch)``), interleaved, on
the same number of torch threads as the service's encoder.  Then it starts two services
(``service.process``), one per mode, builds the same map in each from simulated scans, and at each client
count lets the robots post queries back to back for ``--duration`` seconds to one service, then the
other (the order alternates between client counts).  The raw figures are measured again after the
services stop, and the two measurements are averaged.  The realised mean batch size of each level comes from
the service's ``cctnet_inference_batch_size`` histogram (``/metrics``).  The service overhead is
``(1000 / requests_per_s) / raw_ms_per_scan - 1``, with the raw figure at the measured batch size nearest
the realised one.  The robots run in this process, so
the client's own HTTP work shares the machine with the service, as a robot fleet's would not.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, latency_stats, sim_scans, time_calls, write_result

DEFAULT_CLIENTS = (1, 4, 16)
DEFAULT_DURATION_S = 30.0
DEFAULT_KEYFRAMES = 32
DEFAULT_SCANS = 24
DEFAULT_BATCH = 16
DEFAULT_WAIT_MS = 5.0
DEFAULT_TORCH_THREADS = 1  # the service's default encoder threads (service/config.py)
INSERT_CHUNK = 8
QUERY_K = 5
RAW_REPEATS = 5
MAP_NAME = "bench"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "model" / "weights" / "cctnet.pt"


@dataclass(frozen=True)
class Mode:
    name: str
    batch_max_size: int
    batch_max_wait_ms: float

    def env(self, torch_threads: int) -> dict[str, str]:
        return {"CCTNET_BATCH_MAX_SIZE": str(self.batch_max_size),
                "CCTNET_BATCH_MAX_WAIT_MS": str(self.batch_max_wait_ms),
                "CCTNET_TORCH_THREADS": str(torch_threads)}


def ensure_checkpoint(path: Path | None, workdir: Path) -> tuple[Path, str]:
    """The given / shipped checkpoint, else a full-size random-weight CCTNet for the HDL-64E geometry."""
    if path is not None and path.exists():
        return path, f"checkpoint {path}"
    import torch

    from bench.common import sim_spec
    from model.cctnet import CCTNetConfig, build_model
    from model.checkpoint import save_checkpoint

    spec = sim_spec()
    torch.manual_seed(0)
    net = build_model(CCTNetConfig(height=spec.beams, width=spec.width))
    out = workdir / "random-cctnet.pt"
    save_checkpoint(out, net, spec, {"name": "bench-random", "version": "seed0"})
    return out, f"random init (seed 0), default CCTNetConfig {spec.beams}x{spec.width}"


def raw_model_ms(checkpoint: Path, scans: list[np.ndarray], batches: tuple[int, ...], threads: int,
                 rounds: int = RAW_REPEATS) -> dict[str, float]:
    """Median ms per scan of projection + ``encode`` at each batch size (keys: the sizes as strings),
    the sizes interleaved round by round, and ``projection_ms`` of one scan alone."""
    import torch

    from model.checkpoint import load_model
    from model.range_image import project

    torch.set_num_threads(threads)
    model = load_model(checkpoint)
    sizes = sorted(set(batches))
    chunks = {b: [scans[i % len(scans)] for i in range(b)] for b in sizes}

    def full(chunk: list[np.ndarray]) -> None:
        model.encode(np.stack([project(p, model.spec).range for p in chunk]))

    full(chunks[sizes[0]])  # warm-up
    samples: dict[int, list[float]] = {b: [] for b in sizes}
    for _ in range(rounds):
        for b in sizes:
            samples[b].append(time_calls(lambda b=b: full(chunks[b]), repeats=1, warmup=0)[0] / b)
    out = {str(b): float(np.median(v)) for b, v in samples.items()}
    out["projection_ms"] = float(np.median(time_calls(lambda: project(scans[0], model.spec), rounds)))
    return out


def hit_costs(checkpoint: Path, scans: list[np.ndarray], k: int = QUERY_K, rounds: int = RAW_REPEATS
              ) -> dict[str, float]:
    """In-process cost of the per-query work after the FAISS search, for ``k`` hits: decoding the stored
    column features and estimating the relative yaw hit by hit (what the service does) or in one batch."""
    from model.checkpoint import load_model
    from model.range_image import project
    from model.yaw import estimate_yaw, estimate_yaw_batch
    from service import codec

    model = load_model(checkpoint)
    images = np.stack([project(scans[i % len(scans)], model.spec).range for i in range(k + 1)])
    _, feats = model.encode(images)
    query, refs = feats[0], feats[1:]
    blobs = [codec.encode_features(f) for f in refs]

    def med(fn: Any) -> float:
        return float(np.median(time_calls(fn, rounds)))

    return {"k": k, "decode_features_ms_per_hit": med(lambda: codec.decode_features(blobs[0])),
            "estimate_yaw_ms_per_hit": med(lambda: estimate_yaw(query, refs[0])),
            "estimate_yaw_batch_ms_for_k": med(lambda: estimate_yaw_batch(query, refs))}


def mean_raw(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    """Average of the raw figures taken before and after the service runs (load drifts meanwhile)."""
    return {k: 0.5 * (before[k] + after[k]) for k in before}


def nearest_batch(raw: dict[str, float], mean_batch: float) -> int:
    """The measured raw batch size closest to the service's realised mean batch (ratio scale)."""
    sizes = [int(k) for k in raw if k.isdigit()]
    return min(sizes, key=lambda b: abs(np.log(b) - np.log(max(mean_batch, 1.0))))


def batch_counters(url: str) -> tuple[float, float]:
    """(sum, count) of the service's ``cctnet_inference_batch_size`` histogram, from ``/metrics``."""
    import httpx

    text = httpx.get(f"{url}/metrics", timeout=10.0).text
    values = {}
    for line in text.splitlines():
        if line.startswith(("cctnet_inference_batch_size_sum", "cctnet_inference_batch_size_count")):
            name, value = line.split()[:2]
            values[name.rsplit("_", 1)[1]] = float(value)
    return values.get("sum", 0.0), values.get("count", 0.0)


async def _robots(url: str, scans: list[np.ndarray], clients: int, duration_s: float) -> dict[str, Any]:
    """``clients`` robots posting queries back to back for ``duration_s``; latencies and throughput."""
    from service.client import AsyncClient

    latencies: list[float] = []
    timings: dict[str, list[float]] = {}
    errors: list[str] = []

    async def robot(rid: int, client: AsyncClient, t_end: float) -> None:
        j = 0
        while time.perf_counter() < t_end:
            points = scans[(rid * 7 + j) % len(scans)]
            t0 = time.perf_counter()
            try:
                res = await client.query(MAP_NAME, points, k=QUERY_K)
            except Exception as exc:  # noqa: BLE001 - count and report every failure, keep the load on
                errors.append(f"{type(exc).__name__}: {exc}"[:200])
                continue
            finally:
                j += 1
            latencies.append((time.perf_counter() - t0) * 1e3)
            for key, value in res.timings.items():
                timings.setdefault(key, []).append(float(value))

    async with AsyncClient(url) as client:
        # warm-up: one query per robot, untimed (connections, first batch)
        await asyncio.gather(*(client.query(MAP_NAME, scans[i % len(scans)], k=QUERY_K)
                               for i in range(clients)))
        t_start = time.perf_counter()
        await asyncio.gather(*(robot(r, client, t_start + duration_s) for r in range(clients)))
        elapsed = time.perf_counter() - t_start
    if not latencies:
        raise RuntimeError(f"no query succeeded ({len(errors)} errors, first: {errors[:1]})")
    st = latency_stats(latencies)
    return {"requests": st.n, "elapsed_s": elapsed, "rps": st.n / elapsed, "p50_ms": st.p50_ms,
            "p99_ms": st.p99_ms, "mean_ms": st.mean_ms, "errors": len(errors), "first_errors": errors[:3],
            "server_timings_mean_ms": {k: float(np.mean(v)) for k, v in timings.items()}}


def build_map(url: str, spec_dict: dict[str, Any], scans: list[np.ndarray], keyframes: int) -> None:
    from service.client import Client

    with Client(url) as c:
        c.create_map(MAP_NAME, geometry=spec_dict, index_kind="flat")
        for start in range(0, keyframes, INSERT_CHUNK):
            items = [{"points": scans[i % len(scans)],
                      "pose": {"position": [float(i), 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]},
                      "timestamp": float(i), "session_id": "map"}
                     for i in range(start, min(start + INSERT_CHUNK, keyframes))]
            c.add_keyframes(MAP_NAME, items)


def run(clients: tuple[int, ...] = DEFAULT_CLIENTS, duration_s: float = DEFAULT_DURATION_S,
        keyframes: int = DEFAULT_KEYFRAMES, n_scans: int = DEFAULT_SCANS, batch: int = DEFAULT_BATCH,
        wait_ms: float = DEFAULT_WAIT_MS, torch_threads: int = DEFAULT_TORCH_THREADS,
        checkpoint: Path | None = DEFAULT_CHECKPOINT, scans: list[np.ndarray] | None = None,
        out: Path | None = None) -> dict[str, Any]:
    """Run both modes at every client count; returns the result document (also written as JSON).

    Args:
        scans: (N, 4) float32 point clouds to post (else ``n_scans`` simulated 64-beam scans).
    """
    from model.checkpoint import load_model
    from service.process import ServiceProcess

    modes = (Mode("micro_batching", batch, wait_ms), Mode("no_batching", 1, 0.0))
    scans = scans if scans is not None else sim_scans(n_scans)
    sizes = (1, *(min(c, batch) for c in clients))
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        ckpt, model_note = ensure_checkpoint(checkpoint, Path(tmp))
        spec_dict = load_model(ckpt).spec.to_dict()
        raw_before = raw_model_ms(ckpt, scans, sizes, torch_threads)
        services = {}
        for mode in modes:  # both services up at once; only one is under load at any time
            svc = stack.enter_context(ServiceProcess(Path(tmp) / mode.name, ckpt,
                                                     extra_env=mode.env(torch_threads)))
            build_map(svc.url, spec_dict, scans, keyframes)
            services[mode.name] = svc
        for i, c in enumerate(clients):
            # alternate which mode goes first, so that a load drift does not favour one of them
            for mode in modes if i % 2 == 0 else modes[::-1]:
                url = services[mode.name].url
                s0, n0 = batch_counters(url)
                res = asyncio.run(_robots(url, scans, c, duration_s))
                s1, n1 = batch_counters(url)
                rows.append({"mode": mode.name, "clients": c, "rps": res["rps"], "p50_ms": res["p50_ms"],
                             "p99_ms": res["p99_ms"], "requests": res["requests"], "errors": res["errors"],
                             "mean_batch": (s1 - s0) / (n1 - n0) if n1 > n0 else float("nan"),
                             "loadavg_1m": os.getloadavg()[0], "detail": res})
                print(format_table(rows[-1:], ["mode", "clients", "rps", "p50_ms", "p99_ms", "requests",
                                               "errors", "mean_batch", "loadavg_1m"]), flush=True)
        stack.close()  # stop the services before measuring the raw model again
        raw_after = raw_model_ms(ckpt, scans, sizes, torch_threads)
        post_search = hit_costs(ckpt, scans)
    raw = mean_raw(raw_before, raw_after)
    for r in rows:
        r["raw_batch"] = nearest_batch(raw, r["mean_batch"])
        r["raw_ms_per_scan"] = raw[str(r["raw_batch"])]
        r["overhead"] = (1e3 / r["rps"]) / r["raw_ms_per_scan"] - 1.0
    by = {(r["mode"], r["clients"]): r for r in rows}
    ratios = {}
    for c in clients:
        on, off = by.get(("micro_batching", c)), by.get(("no_batching", c))
        if on and off:
            ratios[str(c)] = on["rps"] / off["rps"]
    for r in rows:
        r["batching_speedup"] = ratios.get(str(r["clients"])) if r["mode"] == "micro_batching" else None
    doc = {"config": {"clients": list(clients), "duration_s": duration_s, "keyframes": keyframes,
                      "scans": len(scans), "points_per_scan_mean": float(np.mean([len(s) for s in scans])),
                      "torch_threads": torch_threads, "modes": [m.__dict__ for m in modes],
                      "model": model_note, "query_k": QUERY_K},
           "raw_model": {"mean": raw, "before": raw_before, "after": raw_after},
           "post_search_costs": post_search,
           "batching_throughput_ratio": ratios, "rows": rows}
    path = write_result("service_load", doc, out)
    print()
    print(format_table(rows, ["mode", "clients", "rps", "p50_ms", "p99_ms", "requests", "errors",
                              "mean_batch", "raw_batch", "raw_ms_per_scan", "overhead", "batching_speedup",
                              "loadavg_1m"]))
    print(f"micro-batching throughput ratio by clients: {ratios}")
    print(f"per-query work after the search (in-process): {post_search}\nwrote {path}")
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--clients", type=int, nargs="+", default=list(DEFAULT_CLIENTS))
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="seconds per client count")
    p.add_argument("--keyframes", type=int, default=DEFAULT_KEYFRAMES)
    p.add_argument("--scans", type=int, default=DEFAULT_SCANS)
    p.add_argument("--batch", type=int, default=DEFAULT_BATCH, help="micro-batching max batch size")
    p.add_argument("--wait-ms", type=float, default=DEFAULT_WAIT_MS, help="micro-batching max wait")
    p.add_argument("--torch-threads", type=int, default=DEFAULT_TORCH_THREADS)
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT,
                   help="model to serve (a random full-size CCTNet when the file does not exist)")
    p.add_argument("--out", type=Path, default=None,
                   help="JSON path (default bench/results/service_load.json)")
    a = p.parse_args(argv)
    run(clients=tuple(a.clients), duration_s=a.duration, keyframes=a.keyframes, n_scans=a.scans,
        batch=a.batch, wait_ms=a.wait_ms, torch_threads=a.torch_threads, checkpoint=a.checkpoint, out=a.out)


if __name__ == "__main__":
    main()
