"""What a query costs on a large map: the same default and descriptor-only queries against maps of
``--sizes`` keyframes, all served at once by live services and interleaved, so the ratios to the smallest
map are measured in one run.

Usage::

    python -m bench.scale [--sizes 1000 100000] [--queries 12] [--scans 8] [--out PATH]

How each map is filled: ``REAL_KEYFRAMES`` keyframes of ``--scans`` simulated HDL-64E scans (``train``
preset, 1 m apart along x) are posted through the API, as in ``bench.recognizer``; the rest of the map is
written through the store's bulk path (``MapStore.add_keyframes``, chunks of ``BULK_CHUNK``) while no service
runs: filler keyframes whose unit descriptors point away from the real ones' mean (the mean reversed plus
noise: they rank below most real keyframes), poses 2 m apart on a line 10 km away, no range image, no
column features, no ring key. The service then builds the map's index from the store at start-up. Every
query carries a pose prior of 1 km around the real keyframes (``prior_of``; a descriptor alone would let the
odd filler into the candidates of an atypical scan, and a filler has no range image to re-score). So the
fillers cost a large map's index work on every query (the FAISS search over every row, the filters' masks
over every row, the ring-key search, the store's look-ups by id) but none of the re-scoring, whose cost is
set by the candidate count: what grows with the map is measured, what does not is the same on both.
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

from bench.common import format_table, sim_scans, write_result

DEFAULT_SIZES = (1000, 100_000)
DEFAULT_QUERIES = 12
DEFAULT_SCANS = 8
# More real keyframes than the descriptor's candidate pool (model.rerank.CANDIDATE_POOL_FACTOR x 75 = 300), so
# that pool holds real keyframes only and a filler is never re-scored
REAL_KEYFRAMES = 400
BULK_CHUNK = 5000
FILLER_OFFSET_M = 10_000.0
FILLER_SPACING_M = 2.0
# Filler descriptors: the real keyframes' mean direction reversed, plus isotropic noise of this norm
FILLER_NOISE = 0.5
QUERY_K = 10
# Every query carries a pose prior around the real keyframes (as a robot with a rough position fix): the
# filter's mask is computed over every row of the map, and no filler, 10 km away, is ever a candidate
PRIOR_RADIUS_M = 1000.0


def prior_of(real: int) -> dict[str, Any]:
    """The queries' filters: a pose prior at the middle of the ``real`` keyframes."""
    return {"pose_prior": {"position": [real / 2, 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]},
            "radius_m": PRIOR_RADIUS_M}


def _bin(points: np.ndarray) -> bytes:
    return np.ascontiguousarray(points, dtype="<f4").tobytes()


def fill_bulk(data_dir: Path, checkpoint: Path, map_name: str, fillers: int, seed: int = 0,
              first_timestamp: float = 0.0) -> float:
    """Write ``fillers`` filler keyframes into the map through the store's bulk path; seconds taken."""
    from service.config import Settings
    from service.store.base import NewKeyframe
    from service.store.sqlite import SqliteMapStore

    store = SqliteMapStore(Settings(data_dir=data_dir, model_path=checkpoint).db_path)
    start = time.perf_counter()
    try:
        record = store.get_map(map_name)
        real = np.stack([kf.descriptor for kf in store.iter_keyframes(record.id)]).astype(np.float64)
        away = -real.mean(axis=0) / np.linalg.norm(real.mean(axis=0))
        rng = np.random.default_rng(seed)
        for lo in range(0, fillers, BULK_CHUNK):
            n = min(BULK_CHUNK, fillers - lo)
            noise = rng.standard_normal((n, len(away))) * (FILLER_NOISE / np.sqrt(len(away)))
            vectors = (away + noise).astype(np.float32)
            vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
            frames = []
            for i in range(n):
                pose = np.eye(4)
                pose[0, 3], pose[1, 3] = FILLER_SPACING_M * (lo + i), FILLER_OFFSET_M
                frames.append(NewKeyframe(pose=pose, timestamp=first_timestamp + lo + i,
                                          robot_id="bulk", session_id="bulk", tags=[], metadata={},
                                          descriptor=vectors[i],
                                          column_features=b"", range_image=None,
                                          model_checksum=record.model_checksum))
            store.add_keyframes(record.id, frames)
    finally:
        store.close()
    return time.perf_counter() - start


def run(sizes: tuple[int, ...] = DEFAULT_SIZES, queries: int = DEFAULT_QUERIES, n_scans: int = DEFAULT_SCANS,
        out: Path | None = None, checkpoint: Path | None = None,
        scans: list[np.ndarray] | None = None, real: int = REAL_KEYFRAMES) -> dict[str, Any]:
    """Args: checkpoint: the model (the packaged one if None); scans: (N, 4) float32 clouds to post (else
    ``n_scans`` simulated HDL-64E scans); real: keyframes posted through the API per map."""
    from bench.recognizer import MAP_NAME, fill
    from model import PACKAGED_CHECKPOINT
    from model.checkpoint import load_model
    from service.client import Client
    from service.process import ServiceProcess

    sizes = tuple(sorted(sizes))
    if sizes[0] < real:
        raise ValueError(f"every size must hold the {real} real keyframes")
    checkpoint = checkpoint or PACKAGED_CHECKPOINT
    scans = scans if scans is not None else sim_scans(n_scans, preset="train")
    spec = load_model(checkpoint).spec
    fill_s: dict[int, float] = {}
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        for size in sizes:
            data = Path(tmp) / str(size)
            with ServiceProcess(data, checkpoint) as svc:
                fill(svc.url, spec, scans, real)
            fill_s[size] = fill_bulk(data, checkpoint, MAP_NAME, size - real, first_timestamp=float(real))
        urls = {}
        for size in sizes:  # the index of each map is built from the store at start-up
            urls[size] = stack.enter_context(ServiceProcess(Path(tmp) / str(size), checkpoint)).url
        clients = {size: stack.enter_context(Client(url, timeout=300.0)) for size, url in urls.items()}
        for size, c in clients.items():
            held = c.get_map(MAP_NAME).keyframes
            if held != size:
                raise RuntimeError(f"the map of size {size} holds {held} keyframes")
        forms = [(size, rerank) for size in sizes for rerank in (True, False)]
        times: dict[tuple[int, bool], list[float]] = {form: [] for form in forms}
        for q in range(queries + 1):
            scan = _bin(scans[(q * 7 + 3) % len(scans)])
            for size, rerank in forms[q % len(forms):] + forms[:q % len(forms)]:
                start = time.perf_counter()
                res = clients[size].query(MAP_NAME, scan_bytes=scan, filename="scan.bin", k=QUERY_K,
                                          rerank=rerank, filters=prior_of(real))
                elapsed = (time.perf_counter() - start) * 1e3
                assert res.ranking == ("range_alignment" if rerank else "descriptor")
                if q:
                    times[size, rerank].append(elapsed)
    rows = []
    for size, rerank in forms:
        p50 = float(np.median(times[size, rerank]))
        base = float(np.median(times[sizes[0], rerank]))
        rows.append({"keyframes": size, "query": "default" if rerank else "descriptor-only", "p50_ms": p50,
                     "p95_ms": float(np.percentile(times[size, rerank], 95)),
                     f"ratio_to_{sizes[0]}": p50 / base, "bulk_fill_s": fill_s[size]})
    doc = {"config": {"sizes": list(sizes), "queries": queries, "scans": len(scans), "k": QUERY_K,
                      "real_keyframes": real, "loadavg_1m_end": os.getloadavg()[0]}, "rows": rows}
    path = write_result("scale", doc, out)
    print(format_table(rows))
    print(f"wrote {path}")
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULT_SIZES))
    p.add_argument("--queries", type=int, default=DEFAULT_QUERIES)
    p.add_argument("--scans", type=int, default=DEFAULT_SCANS)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    run(tuple(args.sizes), args.queries, args.scans, args.out)


if __name__ == "__main__":
    main()
