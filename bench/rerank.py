"""Cost of the service's re-ranking stage per query: decoding the candidates' stored range images and
aligning the query with them (model/rerank.py), pooled (the default) against unpooled, same run; and the
ring-key term: the query's key (every query) and the candidates' keys (computed once per keyframe, at
insert; the map's index holds them), so a query's stage costs ``stage_warm``;
``stage_cold`` is what it would cost to compute every candidate's key as well. The lateral views
(``model.rerank.align_lateral`` with the service's default offsets) are timed beside the plain
alignment: ``lateral_over_plain`` is their ratio. The bird's-eye-view term
(``service.search.StoreSource.bev_grids``: the candidates' grids built from their decoded images, then
``model.bev.register``) is timed too: ``bev_over_lateral`` is its cost against the lateral alignment's, and
``stage_bev_p50_ms`` the stage with it. A map holds its keyframes' grids between queries
(service/bev_cache.py): ``bev_p50_ms`` builds every grid (an empty cache, each query), ``bev_held_p50_ms``
finds them all held, and ``bev_held_over_built`` is the ratio.

``--bev-reaches R/S[/Y],...`` also times ``model.bev.register`` alone on held grids at other grid
radii ``R`` and shift limits ``S`` (metres), and ``Y`` yaw steps (the service's when left out),
each against the service's own search in the same run (``over_service``), with the FFT side each needs.

Usage::

    python -m bench.rerank [--candidates 25,50,100] [--repeats 20] [--bev-reaches 40/30,60/40/36]
                           [--bev-fft-sides 96] [--out PATH]

``--bev-fft-sides S,...`` times ``model.bev.register`` at the service's reach with its FFTs
padded to other sides (the same results, bit for bit) against the side the service takes. The
configs of ``--bev-reaches`` and ``--bev-fft-sides`` are timed interleaved, one call each per round.

The images are simulated HDL-64E scans projected to 64 x 900 and stored with the service's codec, so the
decode step is the service's own. The ratios (unpooled / pooled alignment, decode share) are the figures to
compare across machines; the milliseconds describe this run and its load (recorded).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, latency_stats, sim_scans, time_calls, write_result

DEFAULT_CANDIDATES = (25, 50, 100)
DEFAULT_REPEATS = 20
DISTINCT_SCANS = 24  # candidates reuse these images; the cost does not depend on which scans they are


def measure(candidates: tuple[int, ...], repeats: int) -> dict[str, Any]:
    from model.baselines.scan_context import ScanContext
    from model.range_image import PRESETS, range_image
    from model.rerank import LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M, align, align_lateral
    from service import codec
    from service.index import MapIndex
    from service.search import StoreSource

    def bev_match(index, ids, query, images, spec):  # noqa: ANN001, ANN202 - the service's BEV term
        from model.bev import BevConfig, raised_points, register

        config = BevConfig()
        by_id = dict(zip(ids, images, strict=True))
        grids = StoreSource(None, index).bev_grids(ids, lambda wanted: [by_id[k] for k in wanted], spec,
                                                   config)
        return register(raised_points(query, spec, config.raised_m), grids, config)

    spec = PRESETS["HDL-64E"]
    images = [range_image(scan[:, :3], spec) for scan in sim_scans(DISTINCT_SCANS, preset="train")]
    blobs = [codec.encode_range_image(img) for img in images]
    query = images[0]
    method = ScanContext(spec)
    rows = []
    for n in candidates:
        chosen = [blobs[i % len(blobs)] for i in range(n)]
        decoded = np.stack([codec.decode_range_image(b) for b in chosen])
        decode = latency_stats(time_calls(lambda c=chosen: [codec.decode_range_image(b) for b in c], repeats))
        pooled = latency_stats(time_calls(lambda d=decoded: align(query, d), repeats))
        unpooled = latency_stats(time_calls(lambda d=decoded: align(query, d, 1, 1), repeats))
        lateral = latency_stats(time_calls(lambda d=decoded: align_lateral(
            query, d, spec, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M), repeats))
        keys = latency_stats(time_calls(lambda d=decoded: method.ring_keys(d), repeats))
        query_key = latency_stats(time_calls(lambda: method.ring_keys(query[None]), repeats))
        ids, empty, held = list(range(n)), MapIndex(1, bev_grid_capacity=0), MapIndex(1, bev_grid_capacity=n)
        bev_match(held, ids, query, list(decoded), spec)  # fills the cache
        bev, bev_held = (latency_stats(time_calls(
            lambda d=decoded, i=index, k=ids: bev_match(i, k, query, list(d), spec), repeats))
            for index in (empty, held))
        rows.append({"candidates": n, "decode_p50_ms": decode.p50_ms, "align_pooled_p50_ms": pooled.p50_ms,
                     "align_unpooled_p50_ms": unpooled.p50_ms,
                     "unpooled_over_pooled": unpooled.p50_ms / pooled.p50_ms,
                     "lateral_offsets_m": list(LATERAL_OFFSETS_M), "align_lateral_p50_ms": lateral.p50_ms,
                     "lateral_over_plain": lateral.p50_ms / pooled.p50_ms,
                     "stage_p50_ms": decode.p50_ms + lateral.p50_ms,
                     "query_ring_key_p50_ms": query_key.p50_ms, "ring_keys_p50_ms": keys.p50_ms,
                     "stage_warm_p50_ms": decode.p50_ms + lateral.p50_ms + query_key.p50_ms,
                     "stage_cold_p50_ms": decode.p50_ms + lateral.p50_ms + query_key.p50_ms + keys.p50_ms,
                     "bev_p50_ms": bev.p50_ms, "bev_over_lateral": bev.p50_ms / lateral.p50_ms,
                     "stage_bev_p50_ms": decode.p50_ms + lateral.p50_ms + query_key.p50_ms + bev.p50_ms,
                     "bev_held_p50_ms": bev_held.p50_ms, "bev_held_over_built": bev_held.p50_ms / bev.p50_ms,
                     "decode_share": decode.p50_ms / (decode.p50_ms + lateral.p50_ms),
                     "blob_kib": float(np.mean([len(b) for b in chosen]) / 1024)})
    return {"repeats": repeats, "rows": rows}


def parse_reaches(text: str) -> list[tuple[float, float, int]]:
    """``R/S[/Y],...``: grid radius and largest shift, metres, and the yaw steps (``model.bev.YAW_STEPS``
    when left out)."""
    from model.bev import YAW_STEPS

    reaches = []
    for item in text.split(","):
        values = item.split("/")
        if len(values) not in (2, 3):
            raise ValueError(f"a reach is R/S or R/S/Y, got {item!r}")
        yaw_steps = int(values[2]) if len(values) == 3 else YAW_STEPS
        reaches.append((float(values[0]), float(values[1]), yaw_steps))
    return reaches


def measure_bev_reaches(candidates: tuple[int, ...], reaches: list[tuple[float, float, int]],
                        repeats: int) -> list[dict[str, Any]]:
    """``model.bev.register`` of one query onto ``n`` held grids at each reach, and at the service's."""
    from dataclasses import replace

    from model.bev import BevConfig

    service = BevConfig()
    configs = {f"{r:g}/{s:g}/{y}": replace(service, radius_m=r, max_shift_m=s, yaw_steps=y)
               for r, s, y in [(service.radius_m, service.max_shift_m, service.yaw_steps), *reaches]}
    return [{"candidates": row.pop("candidates"), "reach": row.pop("label"), **row}
            for row in _time_register(candidates, configs, repeats)]


def measure_bev_fft_sides(candidates: tuple[int, ...], sides: list[int],
                          repeats: int) -> list[dict[str, Any]]:
    """``model.bev.register`` at the service's reach with the FFT padded to each side, against the side the
    service takes (``model.bev.fast_fft_size``): the same values (tests/test_bev.py), other costs."""
    from dataclasses import replace

    from model.bev import BevConfig

    service = BevConfig()
    configs = {"service": service, **{f"side {side}": replace(service, fft_side=side) for side in sides}}
    return _time_register(candidates, configs, repeats)


def _time_register(candidates: tuple[int, ...], configs: dict[str, Any],
                   repeats: int) -> list[dict[str, Any]]:
    """p50 of ``model.bev.register`` of one query onto ``n`` held grids per config (the first is the base of
    ``over_service``), configs interleaved within each round of calls."""
    from model.bev import occupancy, raised_points, register
    from model.range_image import PRESETS, range_image

    spec = PRESETS["HDL-64E"]
    points = [raised_points(range_image(scan[:, :3], spec), spec)
              for scan in sim_scans(DISTINCT_SCANS, preset="train")]
    rows = []
    for n in candidates:
        grids = {label: np.stack([occupancy(points[i % len(points)], config) for i in range(n)])
                 for label, config in configs.items()}
        calls = {label: (lambda g=grids[label], c=config: register(points[0], g, c))
                 for label, config in configs.items()}
        times: dict[str, list[float]] = {label: time_calls(call, 1) for label, call in calls.items()}
        for _ in range(repeats - 1):
            for label, call in calls.items():
                times[label] += time_calls(call, 1, warmup=0)
        p50 = {label: latency_stats(timed).p50_ms for label, timed in times.items()}
        base = next(iter(p50.values()))
        rows += [{"candidates": n, "label": label, "fft_size": configs[label].fft_size,
                  "register_p50_ms": ms, "over_service": ms / base} for label, ms in p50.items()]
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--candidates", default=",".join(map(str, DEFAULT_CANDIDATES)))
    p.add_argument("--repeats", type=int, default=DEFAULT_REPEATS)
    p.add_argument("--bev-reaches", default="", help="R/S[/Y],...: also time the BEV registration at these "
                   "grid radii / shift limits (m) / yaw steps against the service's")
    p.add_argument("--bev-fft-sides", default="", help="S,...: also time the BEV registration with its FFTs "
                   "padded to these sides against the service's (the same values, other costs)")
    p.add_argument("--out", type=Path, default=None, help="JSON result [bench/results/rerank.json]")
    args = p.parse_args(argv)
    candidates = tuple(int(c) for c in args.candidates.split(","))
    result = measure(candidates, args.repeats)
    print(format_table(result["rows"]))
    if args.bev_reaches:
        reaches = parse_reaches(args.bev_reaches)
        result["bev_reaches"] = measure_bev_reaches(candidates, reaches, args.repeats)
        print(format_table(result["bev_reaches"]))
    if args.bev_fft_sides:
        sides = [int(side) for side in args.bev_fft_sides.split(",")]
        result["bev_fft_sides"] = measure_bev_fft_sides(candidates, sides, args.repeats)
        print(format_table(result["bev_fft_sides"]))
    print(f"wrote {write_result('rerank', result, args.out)}")


if __name__ == "__main__":
    main()
