"""Search benchmark: FAISS exact (flat) against HNSW and IVF on maps of synthetic CCTNet-like descriptors.

Usage::

    python -m bench.search --sizes 10000 100000 1000000 --queries 1000

Descriptors.  Real keyframe descriptors are not uniform on the sphere: they share a common mean
direction (every NetVLAD output has positive mass on the same clusters), places spread along a
low-dimensional manifold, and the keyframes of one place sit close together.  The generator draws

* place centres ``c = mean_weight * mu + A z``, with ``A`` (dim x latent) a random basis scaled by a
  decaying spectrum (``j ** -spectrum_decay``), so variance concentrates in a few directions, as in PCA
  spectra of learned descriptors; ``z`` follows a random walk along each driven sequence
  (``z' = rho z + sqrt(1 - rho^2) e``, a fresh start every ``places_per_sequence`` places), so the map is a
  set of continuous trajectories in descriptor space where neighbouring places look alike;
* ``keyframes_per_place`` keyframes per place, ``normalise(c + place_noise * e)`` with isotropic ``e``;
* queries: mostly revisits (a random mapped place, fresh noise of the same scale) and a
  ``novel_query_fraction`` from places never mapped (fresh ``z``), whose top-1 is an unrelated keyframe.

The generator's measured statistics (mean cosine of random pairs, of same-place pairs, and of each query
to its exact top-1) are written to the result, so the difficulty is stated, not assumed.  Several keyframes
per place make the exact top-1 a near-tie, the hard case for approximate search; recall@1 counts a hit
when the approximate top-1 is the exact top-1 or scores within ``TIE_EPS`` of it.

Latency is single-query (one ``search`` call per query, k = ``--k``) with FAISS on ``--threads`` threads
(default 1: the service runs queries from concurrent requests, one per worker).  Ground truth comes from
an exact batched search.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, latency_stats, write_result

DIM = 256
TIE_EPS = 1e-5  # scores this close to the exact top-1 count as the same answer (float32 rounding)
GEN_CHUNK = 100_000  # descriptors generated (and added to indexes) per chunk, bounds peak memory
STATS_PAIRS = 20_000  # random pairs sampled to describe the generator
MIN_TIMED_QUERIES = 50  # a latency figure rests on at least this many queries ...
QUERY_BUDGET_S = 30.0  # ... and beyond it, at most this long per configuration (slow flat at 1M)
WARMUP_QUERIES = 5
DEFAULT_SIZES = (10_000, 100_000, 1_000_000)
DEFAULT_HNSW_M = 32
DEFAULT_HNSW_EF_CONSTRUCTION = 40
DEFAULT_EF_SEARCH = (16, 32, 64, 128, 256)
DEFAULT_NPROBE = (8, 16, 32, 64)
IVF_LISTS_PER_SQRT_N = 4  # nlist = 4 * sqrt(n), the usual FAISS guideline range is 4..16 sqrt(n)
IVF_TRAIN_POINTS_PER_LIST = 50


@dataclass(frozen=True)
class DescriptorModel:
    """Parameters of the synthetic descriptor distribution (see the module docstring)."""

    dim: int = DIM
    latent_dim: int = 32
    spectrum_decay: float = 0.5
    mean_weight: float = 1.0
    keyframes_per_place: int = 10
    place_noise: float = 0.35
    walk_rho: float = 0.9
    places_per_sequence: int = 500
    novel_query_fraction: float = 0.2
    seed: int = 0


@dataclass
class SyntheticMap:
    """Map descriptors (row-normalised float32) plus the generator's place structure for queries."""

    model: DescriptorModel
    descriptors: np.ndarray
    centres: np.ndarray  # unnormalised place centres, [n_places, dim]
    mean_dir: np.ndarray
    basis: np.ndarray

    @property
    def n(self) -> int:
        return int(self.descriptors.shape[0])


def _normalise(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _noisy(centres: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    eps = rng.standard_normal(centres.shape, dtype=np.float32)
    # isotropic noise scaled so its norm is ``noise`` times the mean centre norm (independent of dim)
    return _normalise(centres + noise * eps / math.sqrt(centres.shape[1]) * _centre_scale(centres))


def _centre_scale(centres: np.ndarray) -> float:
    return float(np.linalg.norm(centres, axis=1).mean())


def make_map(n: int, model: DescriptorModel) -> SyntheticMap:
    """Draw ``n`` keyframe descriptors (places in blocks of ``keyframes_per_place``, like a trajectory)."""
    if n < 1:
        raise ValueError(f"map size must be >= 1, got {n}")
    if model.keyframes_per_place < 1 or model.places_per_sequence < 1:
        raise ValueError("keyframes_per_place and places_per_sequence must be >= 1")
    if not 0.0 <= model.walk_rho < 1.0:
        raise ValueError(f"walk_rho must be in [0, 1), got {model.walk_rho}")
    rng = np.random.default_rng(model.seed)
    mean_dir = _normalise(rng.standard_normal((1, model.dim)))[0]
    scales = np.arange(1, model.latent_dim + 1, dtype=np.float32) ** -model.spectrum_decay
    basis = (rng.standard_normal((model.dim, model.latent_dim)).astype(np.float32)
             / math.sqrt(model.dim)) * scales
    basis *= 1.0 / np.linalg.norm(scales)  # total latent variance 1, comparable to mean_weight
    n_places = math.ceil(n / model.keyframes_per_place)
    z = _random_walks(n_places, model, rng)
    # both terms have unit expected norm, so mean_weight sets the cosine shared by unrelated places
    centres = (model.mean_weight * mean_dir + z @ basis.T).astype(np.float32)
    out = np.empty((n, model.dim), dtype=np.float32)
    for start in range(0, n, GEN_CHUNK):
        stop = min(n, start + GEN_CHUNK)
        place = np.arange(start, stop) // model.keyframes_per_place
        out[start:stop] = _noisy(centres[place], model.place_noise, rng)
    return SyntheticMap(model=model, descriptors=out, centres=centres, mean_dir=mean_dir, basis=basis)


def _random_walks(n_places: int, model: DescriptorModel, rng: np.random.Generator) -> np.ndarray:
    """Latent place codes, N(0, I) marginally, correlated ``walk_rho`` between consecutive places."""
    step = rng.standard_normal((n_places, model.latent_dim), dtype=np.float32)
    z = np.empty_like(step)
    keep = np.float32(model.walk_rho)
    fresh = np.float32(math.sqrt(1.0 - model.walk_rho ** 2))
    for p in range(n_places):
        if p % model.places_per_sequence == 0:
            z[p] = step[p]
        else:
            z[p] = keep * z[p - 1] + fresh * step[p]
    return z


def make_queries(smap: SyntheticMap, nq: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Revisits of random mapped places plus a ``novel_query_fraction`` of never-mapped places.

    Returns (queries [nq, dim], novel mask [nq] bool).
    """
    model = smap.model
    rng = np.random.default_rng(seed)
    centres = smap.centres[rng.integers(0, smap.centres.shape[0], size=nq)].copy()
    novel = rng.random(nq) < model.novel_query_fraction
    z = rng.standard_normal((int(novel.sum()), model.latent_dim), dtype=np.float32)
    centres[novel] = model.mean_weight * smap.mean_dir + z @ smap.basis.T
    return _noisy(centres, model.place_noise, rng), novel


def describe(smap: SyntheticMap, seed: int) -> dict[str, float]:
    """Mean cosine of random keyframe pairs and of same-place pairs (how clustered the map is)."""
    rng = np.random.default_rng(seed)
    x = smap.descriptors
    kpp = smap.model.keyframes_per_place
    i = rng.integers(0, smap.n, STATS_PAIRS)
    j = rng.integers(0, smap.n, STATS_PAIRS)
    random_cos = np.einsum("ij,ij->i", x[i], x[j])
    base = (i // kpp) * kpp
    j_same = np.minimum(base + (i - base + 1 + rng.integers(0, max(kpp - 1, 1), STATS_PAIRS)) % kpp,
                        smap.n - 1)
    same = j_same != i
    same_cos = np.einsum("ij,ij->i", x[i[same]], x[j_same[same]])
    sample = x[rng.choice(smap.n, min(smap.n, STATS_PAIRS), replace=False)]
    return {"random_pair_cos_mean": float(random_cos.mean()), "random_pair_cos_p99": float(
        np.percentile(random_cos, 99)), "same_place_cos_mean": float(same_cos.mean()) if same.any() else
        float("nan"), "participation_ratio": participation_ratio(sample)}


def participation_ratio(x: np.ndarray) -> float:
    """Effective dimensionality ``(sum l)^2 / sum l^2`` of the covariance eigenvalues ``l`` of rows ``x``."""
    centred = x - x.mean(axis=0, keepdims=True)
    eig = np.linalg.eigvalsh(centred.T @ centred / max(len(x) - 1, 1))
    eig = np.clip(eig, 0.0, None)
    return float(eig.sum() ** 2 / max((eig**2).sum(), np.finfo(np.float64).tiny))


def real_stats(checkpoint: Path, sequence: Path, frames: int, same_m: float = 3.0,
               different_m: float = 30.0, batch: int = 8) -> dict[str, float]:
    """The generator's statistics measured on a trained model's descriptors of a real (or simulated)
    KITTI-layout sequence: same place = poses within ``same_m``, different = beyond ``different_m``."""
    from tqdm import tqdm

    from model.checkpoint import load_model
    from model.datasets import KittiSequence
    from model.range_image import project

    model = load_model(checkpoint)
    seq = KittiSequence(sequence)
    idx = np.linspace(0, len(seq) - 1, min(frames, len(seq))).round().astype(int)
    desc = []
    for start in tqdm(range(0, len(idx), batch), desc="encode", leave=False):
        images = np.stack([project(seq[int(i)].points, model.spec).range for i in idx[start:start + batch]])
        desc.append(model.encode(images)[0])
    d = np.concatenate(desc)
    pos = seq.poses[idx, :3, 3]
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    cos = d @ d.T
    upper = np.triu(np.ones_like(cos, dtype=bool), k=1)
    same, diff = upper & (dist < same_m), upper & (dist > different_m)
    return {"frames": int(len(idx)), "random_pair_cos_mean": float(cos[diff].mean()),
            "random_pair_cos_p99": float(np.percentile(cos[diff], 99)),
            "same_place_cos_mean": float(cos[same].mean()) if same.any() else float("nan"),
            "same_place_pairs": int(same.sum()), "participation_ratio": participation_ratio(d)}


# --------------------------------------------------------------------------------------------- indexes
@dataclass
class IndexSpec:
    """One index family and its build parameters; ``sweep`` are the search-time settings to try."""

    kind: str  # "flat" | "hnsw" | "ivf"
    params: dict[str, int] = field(default_factory=dict)
    sweep: tuple[int, ...] = (0,)

    @property
    def label(self) -> str:
        extra = ",".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.kind}({extra})" if extra else self.kind


def _chunks(x: np.ndarray) -> Iterator[np.ndarray]:
    for start in range(0, x.shape[0], GEN_CHUNK):
        yield x[start:start + GEN_CHUNK]


def build_index(spec: IndexSpec, xb: np.ndarray, seed: int) -> tuple[Any, float]:
    """Build the index described by ``spec`` on ``xb``; returns (index, seconds incl. training)."""
    import faiss

    d = xb.shape[1]
    t0 = time.perf_counter()
    if spec.kind == "flat":
        index = faiss.IndexFlatIP(d)
    elif spec.kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, spec.params["M"], faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efConstruction = spec.params["efConstruction"]
    elif spec.kind == "ivf":
        quantizer = faiss.IndexFlatIP(d)
        nlist = spec.params["nlist"]
        index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_INNER_PRODUCT)
        rng = np.random.default_rng(seed)
        n_train = min(xb.shape[0], nlist * IVF_TRAIN_POINTS_PER_LIST)
        index.train(xb[rng.choice(xb.shape[0], n_train, replace=False)])
    else:
        raise ValueError(f"unknown index kind {spec.kind!r}")
    from tqdm import tqdm

    for chunk in tqdm(list(_chunks(xb)), desc=f"add {spec.label} n={xb.shape[0]}", leave=False):
        index.add(chunk)
    return index, time.perf_counter() - t0


def set_search_param(index: Any, kind: str, value: int) -> str:
    """Apply the swept search-time setting; returns its name for the table."""
    if kind == "hnsw":
        index.hnsw.efSearch = value
        return f"efSearch={value}"
    if kind == "ivf":
        index.nprobe = value
        return f"nprobe={value}"
    return "-"


def index_bytes(index: Any) -> int:
    """Serialised size of the index: what it costs in RAM and on disk, give or take allocator slack."""
    import faiss

    fd, path = tempfile.mkstemp(suffix=".faiss")
    os.close(fd)
    try:
        faiss.write_index(index, path)
        return os.path.getsize(path)
    finally:
        os.unlink(path)


def exact_top1(xb: np.ndarray, xq: np.ndarray, threads: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact inner-product top-1 (ids, scores) by a batched flat search on ``threads`` threads."""
    import faiss

    faiss.omp_set_num_threads(threads)
    index = faiss.IndexFlatIP(xb.shape[1])
    index.add(xb)
    scores, ids = index.search(xq, 1)
    return ids[:, 0], scores[:, 0]


def time_single_queries(index: Any, xq: np.ndarray, k: int) -> tuple[list[float], np.ndarray, np.ndarray]:
    """One search call per query; returns (latencies ms, top-1 ids, top-1 scores) for the timed queries."""
    for i in range(min(WARMUP_QUERIES, xq.shape[0])):
        index.search(xq[i:i + 1], k)
    lat, ids, scores = [], [], []
    t_start = time.perf_counter()
    for i in range(xq.shape[0]):
        t0 = time.perf_counter_ns()
        s, j = index.search(xq[i:i + 1], k)
        lat.append((time.perf_counter_ns() - t0) / 1e6)
        ids.append(j[0, 0])
        scores.append(s[0, 0])
        if i + 1 >= MIN_TIMED_QUERIES and time.perf_counter() - t_start > QUERY_BUDGET_S:
            break
    return lat, np.asarray(ids), np.asarray(scores, dtype=np.float32)


def top1_hits(ids: np.ndarray, scores: np.ndarray, gt_ids: np.ndarray, gt_scores: np.ndarray) -> np.ndarray:
    """Per query: is the top-1 the exact top-1 (or a tie within TIE_EPS)? Compares the first len(ids)."""
    n = ids.shape[0]
    if n == 0:
        raise ValueError("no queries")
    return (ids == gt_ids[:n]) | (scores >= gt_scores[:n] - TIE_EPS)


def _mean_or_none(x: np.ndarray) -> float | None:
    return float(x.mean()) if x.size else None


def default_specs(n: int, hnsw_m: int, ef_construction: int, ef_search: tuple[int, ...],
                  nprobe: tuple[int, ...], with_ivf: bool) -> list[IndexSpec]:
    specs = [IndexSpec("flat"),
             IndexSpec("hnsw", {"M": hnsw_m, "efConstruction": ef_construction}, ef_search)]
    if with_ivf:
        nlist = max(1, int(IVF_LISTS_PER_SQRT_N * math.sqrt(n)))
        # nprobe beyond nlist means "all lists" (exact search), so clamp rather than drop
        specs.append(IndexSpec("ivf", {"nlist": nlist}, tuple(sorted({min(p, nlist) for p in nprobe}))))
    return specs


def run(sizes: tuple[int, ...] = DEFAULT_SIZES, queries: int = 1000, k: int = 10, threads: int = 1,
        gt_threads: int = 2, hnsw_m: int = DEFAULT_HNSW_M,
        ef_construction: int = DEFAULT_HNSW_EF_CONSTRUCTION, ef_search: tuple[int, ...] = DEFAULT_EF_SEARCH,
        nprobe: tuple[int, ...] = DEFAULT_NPROBE, with_ivf: bool = True,
        model: DescriptorModel | None = None, build_threads: int = 2,
        out: Path | None = None) -> dict[str, Any]:
    """Run the whole benchmark; returns the result document (also written as JSON)."""
    import faiss

    model = model or DescriptorModel()
    rows: list[dict[str, Any]] = []
    generator_stats: dict[str, dict[str, float]] = {}
    for n in sizes:
        smap = make_map(n, model)
        xq, novel = make_queries(smap, queries, seed=model.seed + 1)
        generator_stats[str(n)] = describe(smap, seed=model.seed + 2)
        gt_ids, gt_scores = exact_top1(smap.descriptors, xq, gt_threads)
        generator_stats[str(n)]["query_top1_cos_mean"] = float(gt_scores.mean())
        flat_p50 = None
        for spec in default_specs(n, hnsw_m, ef_construction, ef_search, nprobe, with_ivf):
            faiss.omp_set_num_threads(build_threads)
            index, build_s = build_index(spec, smap.descriptors, seed=model.seed)
            size_b = index_bytes(index)
            faiss.omp_set_num_threads(threads)
            for value in spec.sweep:
                setting = set_search_param(index, spec.kind, value)
                lat, ids, scores = time_single_queries(index, xq, k)
                st = latency_stats(lat)
                hits = top1_hits(ids, scores, gt_ids, gt_scores)
                if spec.kind == "flat":
                    flat_p50 = st.p50_ms
                rows.append({
                    "n": n, "index": spec.label, "search": setting,
                    "p50_ms": st.p50_ms, "p99_ms": st.p99_ms, "mean_ms": st.mean_ms, "queries": st.n,
                    "recall@1": float(hits.mean()),
                    "recall@1_revisit": _mean_or_none(hits[~novel[:hits.size]]),
                    "recall@1_novel": _mean_or_none(hits[novel[:hits.size]]),
                    "speedup_vs_flat": (flat_p50 / st.p50_ms) if flat_p50 else None,
                    "bytes_per_kf": size_b / n, "build_s": build_s,
                    "loadavg_1m": os.getloadavg()[0],
                })
                print(format_table(rows[-1:]), flush=True)
            del index
            gc.collect()
        del smap, xq
        gc.collect()
    doc = {"config": {"sizes": list(sizes), "queries": queries, "k": k, "search_threads": threads,
                      "build_threads": build_threads, "tie_eps": TIE_EPS,
                      "query_budget_s": QUERY_BUDGET_S, "descriptor_model": asdict(model)},
           "generator_stats": generator_stats, "rows": rows}
    path = write_result("search", doc, out)
    print()
    print(format_table(rows, ["n", "index", "search", "p50_ms", "p99_ms", "recall@1", "recall@1_revisit",
                              "recall@1_novel", "speedup_vs_flat",
                              "bytes_per_kf", "build_s", "queries", "loadavg_1m"]))
    print(f"\nwrote {path}")
    return doc


def plot(doc: dict[str, Any], path: Path) -> Path:
    """Recall@1 against p50 latency, one panel per map size, one line per index family (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    sizes = sorted({r["n"] for r in doc["rows"]})
    fig, axes = plt.subplots(1, len(sizes), figsize=(4.2 * len(sizes), 3.6), squeeze=False)
    for ax, n in zip(axes[0], sizes, strict=True):
        rows = [r for r in doc["rows"] if r["n"] == n]
        for label in dict.fromkeys(r["index"] for r in rows):
            pts = [r for r in rows if r["index"] == label]
            ax.plot([r["p50_ms"] for r in pts], [r["recall@1"] for r in pts], "o-", label=label)
            for r in pts:
                if r["search"] != "-":
                    ax.annotate(r["search"].split("=")[1], (r["p50_ms"], r["recall@1"]), fontsize=7,
                                textcoords="offset points", xytext=(3, -9))
        ax.axhline(0.99, color="grey", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        load = max(r["loadavg_1m"] for r in rows)
        ax.set_title(f"{n:,} keyframes (load <= {load:.1f})", fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
        ax.set_xlabel("p50 single-query latency (ms, log)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("recall@1 vs exact")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(","))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULT_SIZES))
    p.add_argument("--queries", type=int, default=1000)
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--threads", type=int, default=1, help="FAISS threads for the timed single queries")
    p.add_argument("--build-threads", type=int, default=2)
    p.add_argument("--hnsw-m", type=int, default=DEFAULT_HNSW_M)
    p.add_argument("--ef-construction", type=int, default=DEFAULT_HNSW_EF_CONSTRUCTION)
    p.add_argument("--ef-search", type=_ints, default=DEFAULT_EF_SEARCH, help="comma list")
    p.add_argument("--nprobe", type=_ints, default=DEFAULT_NPROBE, help="comma list")
    p.add_argument("--no-ivf", action="store_true")
    p.add_argument("--place-noise", type=float, default=DescriptorModel.place_noise)
    p.add_argument("--out", type=Path, default=None, help="JSON path (default bench/results/search.json)")
    p.add_argument("--plot", type=Path, default=None, help="also write a recall/latency PNG here")
    p.add_argument("--plot-from", type=Path, default=None,
                   help="only plot an existing result JSON (to --plot), run nothing")
    p.add_argument("--real-stats", nargs=2, type=Path, metavar=("CHECKPOINT", "SEQUENCE_DIR"), default=None,
                   help="only print the generator's statistics measured on a model's real descriptors")
    p.add_argument("--real-frames", type=int, default=300)
    a = p.parse_args(argv)
    if a.real_stats is not None:
        real = real_stats(a.real_stats[0], a.real_stats[1], a.real_frames)
        synth = describe(make_map(10_000, DescriptorModel(place_noise=a.place_noise)), seed=0)
        print(format_table([{"source": "real", **real}, {"source": "generator (10k)", **synth}],
                           ["source", "random_pair_cos_mean", "random_pair_cos_p99", "same_place_cos_mean",
                            "participation_ratio"]))
        return
    if a.plot_from is not None:
        print(plot(json.loads(a.plot_from.read_text()), a.plot or a.plot_from.with_suffix(".png")))
        return
    doc = run(sizes=tuple(a.sizes), queries=a.queries, k=a.k, threads=a.threads,
              build_threads=a.build_threads, hnsw_m=a.hnsw_m, ef_construction=a.ef_construction,
              ef_search=a.ef_search, nprobe=a.nprobe, with_ivf=not a.no_ivf,
              model=DescriptorModel(place_noise=a.place_noise), out=a.out)
    if a.plot is not None:
        print(plot(doc, a.plot))


if __name__ == "__main__":
    main()
