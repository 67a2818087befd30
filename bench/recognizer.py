"""The default profile's query against the descriptor-only query through the live service, and where the
default query's time goes (the recogniser's stages).

Usage::

    python -m bench.recognizer [--keyframes 400] [--queries 20] [--scans 16] [--profile N] [--out PATH]

A real uvicorn process (``service.process``) with the shipped model and the default settings holds a map of
``--keyframes`` keyframes (``--scans`` simulated HDL-64E scans of the ``train`` preset, about 110k points
each, posted as KITTI ``.bin`` bytes and reused cyclically, one metre apart along x). The client then posts
each query scan twice, back to back, in alternating order: once re-ranked (the default profile) and once
with ``rerank: false`` (the descriptor's order, as the ``fast`` profile), and reports the client-side p50 /
p95 of each and their ratio, measured in the same run. Then, in this process, the same map is opened and
the default query is answered by the recogniser directly, and its ``Recognition.stages_ms`` (plus the scan's
decode and encode) are reported as the stage profile, next to the CPU time (``time.process_time``, which a
loaded machine inflates far less than wall time) of the same query in three forms, interleaved: the default
profile, ``rerank: false`` (the descriptor's order, its best 5 still verified, as the service answers it) and
the ``fast`` profile (the descriptor's order, no verification). ``--profile N`` runs the in-process default
queries under cProfile and prints the N functions with the most own time. The milliseconds describe this
machine and its load (recorded); the ratios are the figures to compare.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, latency_stats, rss_mib, sim_scans, write_result

DEFAULT_KEYFRAMES = 400
DEFAULT_QUERIES = 20
DEFAULT_SCANS = 16
INSERT_CHUNK = 16
QUERY_K = 10
MAP_NAME = "bench"
# the second service of --uncached: the per-map caches of service/alignment_cache.py and
# service/verification_cache.py off (the BEV grid cache, service/bev_cache.py, stays on)
UNCACHED_ENV = {"CCTNET_ALIGNMENT_CACHE_PER_MAP": "0", "CCTNET_VERIFICATION_CACHE_PER_MAP": "0"}
VERIFY_MEMORY_ENTRIES = 16


def _bin(points: np.ndarray) -> bytes:
    return np.ascontiguousarray(points, dtype="<f4").tobytes()


def live(url: str, scans: list[np.ndarray], queries: int, variants: dict[str, str] | None = None
         ) -> dict[str, Any]:
    """Client-side latency of default and descriptor-only queries (and default queries to each of
    ``variants``, label -> the URL of a service started with other settings, e.g. ``uncached``),
    interleaved, and the server's timings."""
    from service.client import Client

    forms = {"default": (url, True), "descriptor": (url, False)}
    for label, variant_url in (variants or {}).items():
        forms[f"default_{label}"] = (variant_url, True)
    times: dict[str, list[float]] = {name: [] for name in forms}
    server: dict[str, list[dict[str, float]]] = {name: [] for name in forms}
    clients = {u: Client(u, timeout=120.0) for u in {u for u, _ in forms.values()}}
    try:
        for q in range(queries + 1):
            scan = _bin(scans[(q * 7 + 3) % len(scans)])
            names = list(forms)
            order = names[q % len(names):] + names[:q % len(names)]  # each form first in turn
            for name in order:
                target, rerank = forms[name]
                start = time.perf_counter()
                res = clients[target].query(MAP_NAME, scan_bytes=scan, filename="scan.bin", k=QUERY_K,
                                            rerank=rerank)
                elapsed = (time.perf_counter() - start) * 1e3
                if q == 0:
                    continue  # warm-up round
                times[name].append(elapsed)
                server[name].append(res.timings)
                assert res.ranking == ("range_alignment" if rerank else "descriptor")
    finally:
        for client in clients.values():
            client.close()
    out: dict[str, Any] = {}
    for name in times:
        stats = latency_stats(times[name])
        out[name] = {"p50_ms": stats.p50_ms, "p95_ms": float(np.percentile(times[name], 95)),
                     **{f"server_{k}": float(np.median([t[k] for t in server[name]]))
                        for k in server[name][0]}}
    out["p50_ratio"] = out["default"]["p50_ms"] / out["descriptor"]["p50_ms"]
    out["p95_ratio"] = out["default"]["p95_ms"] / out["descriptor"]["p95_ms"]
    for label in variants or {}:
        for q in ("p50", "p95"):
            ratio = out["default"][f"{q}_ms"] / out[f"default_{label}"][f"{q}_ms"]
            out[f"{q}_ratio_default_over_{label}"] = ratio
    return out


def fill(url: str, spec: Any, scans: list[np.ndarray], keyframes: int) -> None:
    """The bench's map: ``keyframes`` keyframes of the scans, cyclically, 1 m apart along x."""
    from service.client import Client

    with Client(url, timeout=300.0) as c:
        c.create_map(MAP_NAME, geometry=spec.to_dict())
        for start in range(0, keyframes, INSERT_CHUNK):
            c.add_keyframes(MAP_NAME, [
                {"points": scans[i % len(scans)], "timestamp": float(i), "session_id": "map",
                 "pose": {"position": [float(i), 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}}
                for i in range(start, min(keyframes, start + INSERT_CHUNK))])


def stage_profile(data_dir: Path, checkpoint: Path, scans: list[np.ndarray], queries: int,
                  profile_top: int = 0) -> dict[str, Any]:
    """Median ms per stage of the default query, answered by the recogniser in this process; the median CPU
    ms of the default, ``rerank: false`` and ``fast`` forms of each query (interleaved) and their ratios;
    with ``profile_top`` the cProfile lines of the default queries' most expensive functions."""
    import cProfile
    import io
    import pstats

    import torch
    from fastapi.testclient import TestClient

    from model.formats import read_scan
    from model.range_image import LidarSpec, range_image
    from model.recognition import PROFILES, Query
    from service.app import create_app
    from service.config import Settings
    from service.schemas import QueryFilters
    from service.search import MapIndexAdapter, StoreSource, recognizer_for

    settings = Settings(data_dir=data_dir, model_path=checkpoint, auth_enabled=False)
    torch.set_num_threads(settings.torch_threads or torch.get_num_threads())  # the service's torch threads
    stages: list[dict[str, float]] = []
    cpu: dict[str, list[float]] = {"default": [], "rerank_false": [], "fast": []}
    profiler = cProfile.Profile() if profile_top else None
    with TestClient(create_app(settings)) as client:
        state = client.app.state.service
        record = state.store.get_map(MAP_NAME)
        index = state.indexes.get(record.id)
        spec = LidarSpec.from_dict(record.geometry)
        recognizer = recognizer_for(settings.recognizer_config())
        fast = recognizer_for(PROFILES["fast"])
        filters = QueryFilters()
        adapter = MapIndexAdapter(index, lambda: np.zeros(len(index), bool), filters.min_similarity)
        for q in range(queries + 1):
            points = scans[(q * 7 + 3) % len(scans)]
            t0 = time.perf_counter()
            scan = read_scan(_bin(points), None, "scan.bin", settings.max_points)
            image = range_image(scan.points, spec)
            t1 = time.perf_counter()
            descriptor, features = state.model.encode(image[None])
            t2 = time.perf_counter()
            query = Query(image, descriptor[0], spec, features[0])
            forms = {"default": (recognizer, True), "rerank_false": (recognizer, False), "fast": (fast, True)}
            names = list(forms) if q % 2 == 0 else list(forms)[::-1]
            for name in names:
                c0 = time.process_time()
                which, rerank = forms[name]
                call = (which.recognize, query, QUERY_K, adapter, StoreSource(state, index))
                if name == "default" and profiler is not None and q:
                    found = profiler.runcall(*call, rerank=rerank)
                else:
                    found = call[0](*call[1:], rerank=rerank)
                if q:
                    cpu[name].append((time.process_time() - c0) * 1e3)
                if name == "default" and q:
                    stages.append({"decode": (t1 - t0) * 1e3, "encode (torch, in-process)": (t2 - t1) * 1e3,
                                   **found.stages_ms})
        memory = cache_memory(index, spec, scans, settings.recognizer_config())
    names = list(dict.fromkeys(k for s in stages for k in s))
    out: dict[str, Any] = {"stages_ms": {k: float(np.median([s.get(k, 0.0) for s in stages])) for k in names},
                           "cpu_ms": {k: float(np.median(v)) for k, v in cpu.items()}}
    out["cpu_ratio_default_over_rerank_false"] = out["cpu_ms"]["default"] / out["cpu_ms"]["rerank_false"]
    out["cpu_ratio_default_over_fast"] = out["cpu_ms"]["default"] / out["cpu_ms"]["fast"]
    out["cache_memory"] = memory
    if profiler is not None:
        text = io.StringIO()
        pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(profile_top)
        out["cprofile"] = text.getvalue()
    return out


def cache_memory(index: Any, spec: Any, scans: list[np.ndarray], config: Any) -> dict[str, float]:
    """Memory per keyframe of the three per-map caches: the pooled alignment inputs and the BEV grids as
    held (bytes), the verification's prepared clouds as the growth of this process's resident memory while
    ``VERIFY_MEMORY_ENTRIES`` of them are built from the bench's scans (MiB)."""
    import gc

    from model.range_image import range_image
    from model.recognition.verification import _Prepared, scan_cloud  # what the verification cache holds

    held = len(index.alignment_inputs)
    images = [range_image(s[:, :3], spec) for s in scans]
    gc.collect()
    before = rss_mib()
    prepared = [_Prepared(scan_cloud(images[i % len(images)], spec), config)
                for i in range(VERIFY_MEMORY_ENTRIES)]
    gc.collect()
    grown = rss_mib() - before
    return {"alignment_bytes_per_keyframe": index.alignment_inputs.nbytes / held if held else float("nan"),
            "alignment_keyframes_held": held,
            "bev_grid_bytes_per_keyframe": float(-(-index.bev_grids.cells ** 2 // 8)),
            "verification_mib_per_keyframe": grown / len(prepared)}


def run(keyframes: int = DEFAULT_KEYFRAMES, queries: int = DEFAULT_QUERIES, n_scans: int = DEFAULT_SCANS,
        out: Path | None = None, checkpoint: Path | None = None,
        scans: list[np.ndarray] | None = None, profile_top: int = 0,
        uncached: bool = False, variants: dict[str, dict[str, str]] | None = None) -> dict[str, Any]:
    """Args: checkpoint: the model (the packaged one if None); scans: (N, 4) float32 clouds to post (else
    ``n_scans`` simulated HDL-64E scans); uncached: also query a second service holding no alignment inputs
    and no verification clouds (``UNCACHED_ENV``), interleaved with the others; variants: label ->
    environment of a further service each, filled and queried alike (e.g. another
    ``CCTNET_RERANK_BEV_CANDIDATES``)."""
    variants = dict(variants or {})
    if uncached:
        variants["uncached"] = UNCACHED_ENV
    from model import PACKAGED_CHECKPOINT
    from model.checkpoint import load_model
    from service.process import ServiceProcess

    checkpoint = checkpoint or PACKAGED_CHECKPOINT
    scans = scans if scans is not None else sim_scans(n_scans, preset="train")
    spec = load_model(checkpoint).spec
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        with contextlib.ExitStack() as stack:
            svc = stack.enter_context(ServiceProcess(data, checkpoint))
            fill(svc.url, spec, scans, keyframes)
            urls = {}
            for label, env in variants.items():
                other = stack.enter_context(ServiceProcess(Path(tmp) / label, checkpoint, extra_env=env))
                fill(other.url, spec, scans, keyframes)
                urls[label] = other.url
            measured = live(svc.url, scans, queries, urls)
        in_process = stage_profile(data, checkpoint, scans, queries, profile_top)
    profile = in_process["stages_ms"]
    doc = {"config": {"keyframes": keyframes, "queries": queries, "scans": len(scans), "k": QUERY_K,
                      "points_per_scan_mean": float(np.mean([len(s) for s in scans])),
                      "loadavg_1m_end": os.getloadavg()[0]},
           "live": measured, "stage_profile_ms": profile,
           "in_process_cpu_ms": in_process["cpu_ms"],
           "cpu_ratio_default_over_rerank_false": in_process["cpu_ratio_default_over_rerank_false"],
           "cpu_ratio_default_over_fast": in_process["cpu_ratio_default_over_fast"],
           "cache_memory": in_process["cache_memory"]}
    path = write_result("recognizer", doc, out)
    rows = [{"query": name, "p50_ms": measured[name]["p50_ms"], "p95_ms": measured[name]["p95_ms"],
             "server_rerank_ms": measured[name]["server_rerank_ms"],
             "server_search_ms": measured[name]["server_search_ms"],
             "server_decode_ms": measured[name]["server_decode_ms"],
             "server_encode_ms": measured[name]["server_encode_ms"]}
            for name in measured if isinstance(measured[name], dict)]
    print(format_table(rows))
    print(f"default / descriptor-only: p50 {measured['p50_ratio']:.2f}x, p95 {measured['p95_ratio']:.2f}x")
    for label in variants:
        print(f"default / default {label} ({' '.join(f'{k}={v}' for k, v in variants[label].items())}): "
              f"p50 {measured[f'p50_ratio_default_over_{label}']:.2f}x, "
              f"p95 {measured[f'p95_ratio_default_over_{label}']:.2f}x")
    print(format_table([{"stage": k, "ms": v} for k, v in profile.items()]))
    print(format_table([{"in-process query": k, "cpu_ms": v} for k, v in in_process["cpu_ms"].items()]))
    print(f"CPU time, default / rerank false: {in_process['cpu_ratio_default_over_rerank_false']:.2f}x, "
          f"default / fast: {in_process['cpu_ratio_default_over_fast']:.2f}x")
    print(format_table([{"cache": k, "per keyframe": v} for k, v in in_process["cache_memory"].items()]))
    if profile_top:
        print(in_process["cprofile"])
    print(f"wrote {path}")
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--keyframes", type=int, default=DEFAULT_KEYFRAMES)
    p.add_argument("--queries", type=int, default=DEFAULT_QUERIES)
    p.add_argument("--scans", type=int, default=DEFAULT_SCANS)
    p.add_argument("--profile", type=int, default=0, metavar="N",
                   help="cProfile the in-process default queries and print the N costliest functions")
    p.add_argument("--uncached", action="store_true",
                   help="also time default queries to a second service without the alignment and "
                   "verification caches")
    p.add_argument("--variant", action="append", default=[], metavar="LABEL:KEY=VALUE[,KEY=VALUE]",
                   help="also time default queries to a service started with these environment variables")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    variants = {}
    for item in args.variant:
        label, _, pairs = item.partition(":")
        variants[label] = dict(pair.split("=", 1) for pair in pairs.split(",") if pair)
    run(args.keyframes, args.queries, args.scans, args.out, profile_top=args.profile, uncached=args.uncached,
        variants=variants)


if __name__ == "__main__":
    main()
