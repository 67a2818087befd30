"""Descriptor extraction cost of CCTNet against the OverlapTransformer-style baseline (and ablations).

Usage::

    python -m bench.extraction                      # full-size models, 64x900, batches 1 and 16
    python -m bench.extraction --batches 1 --repeats 2 --models cctnet
    python -m bench.extraction --models cctnet_18towns_ft --training-config configs/cctnet_18towns_ft.json
    python -m bench.extraction --pipeline           # issue 6: from points, + Scan Context, 1 and 2 threads

For each model: parameter count, FLOPs per scan (``torch.utils.flop_counter.FlopCounterMode`` on one
forward pass with the MHA fast path off so that attention is counted as plain matmuls/SDPA; a FLOP is
one multiply or one add, so 2 per multiply-accumulate), CPU milliseconds per scan under
``torch.inference_mode`` (the service's path, ``LoadedModel.encode``) at each batch size, and the wall
time of one training step (forward + Eq. 9 loss + backward + Adam) at the paper's batch of 12 (6 queries
x 6 references). ``cpu_ms_per_scan_*`` is the process CPU time of the same calls: on a machine shared
with other jobs it tracks the work done better than wall time (with several threads it also counts
their spin-waiting). Timings interleave the models round by round so that a change of the shared machine's
load hits all of them alike; the table reports medians and the ratio against the baseline.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, time_calls, write_result

DEFAULT_BATCHES = (1, 16)
DEFAULT_REPEATS = 3
DEFAULT_THREADS = 2
TRAIN_BATCH = 12  # the paper: 6 queries + 6 references
EMPTY_FRACTION = 0.2
MAX_RANGE_M = 80.0
MODELS = ("cctnet", "overlap_transformer", "cctnet_rtm_off", "cctnet_circular_off")
DEFAULT_MODELS = ("cctnet", "overlap_transformer")
BASELINE = "overlap_transformer"
GIGA = 1e9
MS_PER_S = 1e3


def model_configs(height: int, width: int) -> dict[str, Any]:
    """Full-size configurations of every benchmarked model."""
    from model.net_config import ARCH_OVERLAP_TRANSFORMER, CCTNetConfig

    base = CCTNetConfig(height=height, width=width)
    return {
        "cctnet": base,
        "overlap_transformer": replace(base, arch=ARCH_OVERLAP_TRANSFORMER),
        "cctnet_rtm_off": replace(base, rtm=False),
        "cctnet_circular_off": replace(base, circular=False),
    }


def config_from_training_json(path: Path, height: int, width: int) -> Any:
    """The model of a training config file (``configs/*.json``: its ``model`` overrides of CCTNetConfig)."""
    import json

    from model.cctnet import CCTNetConfig

    overrides = json.loads(Path(path).read_text()).get("model", {})
    return CCTNetConfig.from_dict({"height": height, "width": width, **overrides})


def random_input(batch: int, height: int, width: int, seed: int = 0) -> Any:
    """Network input from random range images (the cost does not depend on the content)."""
    from model.cctnet import prepare_input

    rng = np.random.default_rng(seed)
    r = rng.uniform(1.0, MAX_RANGE_M, (batch, height, width)).astype(np.float32)
    r[rng.random(r.shape) < EMPTY_FRACTION] = -1.0
    return prepare_input(r)


def count_flops(net: Any, x: Any) -> int:
    """FLOPs of one forward pass of ``net`` on ``x``."""
    import torch
    from torch.nn.attention import SDPBackend, sdpa_kernel
    from torch.utils.flop_counter import FlopCounterMode

    previous = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        counter = FlopCounterMode(display=False)
        # the fused CPU flash-attention kernel has no FLOP formula; the math backend is plain matmuls
        with torch.no_grad(), sdpa_kernel(SDPBackend.MATH), counter:
            net(x)
    finally:
        torch.backends.mha.set_fastpath_enabled(previous)
    return int(counter.get_total_flops())


def train_step_fn(net: Any, x: Any) -> Any:
    """One optimisation step on a batch split into queries and references (random overlap targets)."""
    import torch

    from model.losses import overlap_regression_loss

    half = x.shape[0] // 2
    optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)
    target = torch.rand(half, x.shape[0] - half, generator=torch.Generator().manual_seed(0))

    def step() -> None:
        net.train()
        d = net(x)
        loss = overlap_regression_loss(d[:half], d[half:], target)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()

    return step


def run(
    names: tuple[str, ...] = DEFAULT_MODELS,
    batches: tuple[int, ...] = DEFAULT_BATCHES,
    repeats: int = DEFAULT_REPEATS,
    threads: int = DEFAULT_THREADS,
    height: int = 64,
    width: int = 900,
    train_step: bool = True,
    configs: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Measure every model; returns one row per model (see the module docstring for the columns)."""
    import torch

    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _measure(names, batches, repeats, train_step, configs or model_configs(height, width))
    finally:
        torch.set_num_threads(previous_threads)


def _measure(
    names: tuple[str, ...], batches: tuple[int, ...], repeats: int, train_step: bool, configs: dict[str, Any]
) -> list[dict[str, Any]]:
    import torch
    from tqdm import tqdm

    from model.cctnet import build_model, count_parameters

    unknown = set(names) - set(configs)
    if unknown:
        raise ValueError(f"unknown models {sorted(unknown)}; known: {', '.join(configs)}")
    torch.manual_seed(0)
    nets = {n: build_model(configs[n]).eval() for n in names}
    inputs = {b: random_input(b, configs[names[0]].height, configs[names[0]].width, seed=b) for b in batches}
    rows = {n: {"model": n, "params_M": count_parameters(nets[n]) / 1e6} for n in names}
    for n in names:
        rows[n]["GFLOPs_per_scan"] = count_flops(nets[n], inputs[min(batches)][:1]) / GIGA
    samples: dict[tuple[str, str], list[float]] = {}
    tasks = [(f"ms_per_scan_b{b}", b) for b in batches]
    steps = {}
    if train_step:
        tasks.append(("train_step_s_b12", TRAIN_BATCH))
        train_x = random_input(TRAIN_BATCH, configs[names[0]].height, configs[names[0]].width)
        steps = {n: train_step_fn(nets[n], train_x) for n in names}
    with tqdm(total=repeats * len(tasks) * len(names), desc="extraction bench", unit="run") as bar:
        for _ in range(repeats):  # interleave models within each round
            for column, batch in tasks:
                for n in names:
                    if column.startswith("train"):
                        ms = time_calls(steps[n], repeats=1, warmup=0)[0]
                        samples.setdefault((n, column), []).append(ms / MS_PER_S)
                        nets[n].eval()
                    else:
                        net, x = nets[n], inputs[batch]

                        def call(net: Any = net, x: Any = x) -> None:
                            with torch.inference_mode():
                                net.forward_head(net.forward_features(x))

                        if not samples.get((n, column)):
                            call()  # warm-up: one-off allocations and kernel selection
                        cpu_start = time.process_time()
                        ms = time_calls(call, repeats=1, warmup=0)[0]
                        cpu_ms = (time.process_time() - cpu_start) * MS_PER_S
                        samples.setdefault((n, column), []).append(ms / batch)
                        samples.setdefault((n, f"cpu_{column}"), []).append(cpu_ms / batch)
                    bar.update(1)
    for (n, column), values in samples.items():
        rows[n][column] = float(np.median(values))
    if BASELINE in rows:
        measured = [c for c in rows[BASELINE] if c.endswith(tuple(f"_b{b}" for b in (*batches, TRAIN_BATCH)))]
        for n in names:
            for column in measured:
                rows[n][f"{column}_vs_{BASELINE}"] = rows[n][column] / rows[BASELINE][column]
    return [rows[n] for n in names]


# ------------------------------------------------------------------------------------------------
# Issue 6 part 1: the whole extraction path from points, networks and Scan Context side by side.
PIPELINE_BATCHES = (1, 8, 32)
PIPELINE_THREADS = (1, 2)
PIPELINE_MODELS = ("cctnet", "overlap_transformer", "scan_context", "projection")
PIPELINE_SCANS = 32
SCAN_CONTEXT = "scan_context"
PROJECTION = "projection"  # the range-image projection alone, the part every model above includes
MATMUL_SIZES = (512, 1024, 2048)


def _network_call(net: Any, cfg: Any, spec: Any, chunk: list[np.ndarray]) -> Callable[[], None]:
    """Points -> range images (Eq. 1-2) -> network input -> descriptors, for one batch."""
    import torch

    from model.cctnet import prepare_input
    from model.range_image import project

    def call() -> None:
        images = np.stack([project(p, spec).range for p in chunk])
        with torch.inference_mode():
            net.forward_head(net.forward_features(prepare_input(images, cfg.range_scale)))

    return call


def _scan_context_call(sc: Any, spec: Any, chunk: list[np.ndarray]) -> Callable[[], None]:
    """Points -> range image -> Scan Context grid, one scan after the other (it has no batched form)."""
    from model.range_image import project

    def call() -> None:
        for p in chunk:
            sc.describe(project(p, spec).range)

    return call


def _projection_call(spec: Any, chunk: list[np.ndarray]) -> Callable[[], None]:
    """Points -> range image only: the share of every row above that is not the descriptor."""
    from model.range_image import project

    def call() -> None:
        for p in chunk:
            project(p, spec)

    return call


def run_pipeline(
    names: tuple[str, ...] = PIPELINE_MODELS,
    batches: tuple[int, ...] = PIPELINE_BATCHES,
    threads: tuple[int, ...] = PIPELINE_THREADS,
    repeats: int = DEFAULT_REPEATS,
    scans: list[np.ndarray] | None = None,
    configs: dict[str, Any] | None = None,
    spec: Any = None,
    matmul_sizes: tuple[int, ...] = MATMUL_SIZES,
) -> dict[str, Any]:
    """Issue 6 part 1: ms per scan from points (projection included) for the networks and Scan Context,
    at each batch size and thread count, interleaved round by round; achieved GFLOP/s of the networks
    against the best fp32 matmul rate measured in the same run at the same thread count."""
    import torch
    from tqdm import tqdm

    from bench.common import matmul_gflops, sim_scans, sim_spec
    from model.baselines.scan_context import ScanContext
    from model.cctnet import build_model, prepare_input
    from model.range_image import project

    spec = spec if spec is not None else sim_spec()
    scans = scans if scans is not None else sim_scans(PIPELINE_SCANS)
    configs = configs or model_configs(spec.beams, spec.width)
    extra = (SCAN_CONTEXT, PROJECTION)
    unknown = set(names) - set(configs) - set(extra)
    if unknown:
        raise ValueError(f"unknown models {sorted(unknown)}; known: {', '.join([*configs, *extra])}")
    before = torch.get_num_threads()
    torch.manual_seed(0)
    nets = {n: build_model(configs[n]).eval() for n in names if n not in extra}
    gflops = {}
    for n, net in nets.items():
        x = prepare_input(project(scans[0], spec).range[None], configs[n].range_scale)
        gflops[n] = count_flops(net, x) / GIGA
    sc = ScanContext(spec)
    calls = {}
    for b in batches:
        chunk = [scans[i % len(scans)] for i in range(b)]
        for n in names:
            if n == SCAN_CONTEXT:
                calls[(n, b)] = _scan_context_call(sc, spec, chunk)
            elif n == PROJECTION:
                calls[(n, b)] = _projection_call(spec, chunk)
            else:
                calls[(n, b)] = _network_call(nets[n], configs[n], spec, chunk)
    rows, ceilings, cpu_ceilings = [], {}, {}
    try:
        for t in threads:
            torch.set_num_threads(t)
            ceilings[t] = max(matmul_gflops(t, size) for size in matmul_sizes)
            cpu_ceilings[t] = max(matmul_gflops(t, size, cpu_time=True) for size in matmul_sizes)
            samples: dict[tuple[str, int], list[float]] = {}
            cpu: dict[tuple[str, int], list[float]] = {}
            for call in calls.values():
                call()  # warm-up
            with tqdm(total=repeats * len(calls), desc=f"extraction pipeline threads={t}", unit="run") as bar:
                for _ in range(repeats):
                    for (n, b), call in calls.items():
                        c0 = time.process_time()
                        samples.setdefault((n, b), []).append(time_calls(call, 1, warmup=0)[0] / b)
                        cpu.setdefault((n, b), []).append((time.process_time() - c0) * MS_PER_S / b)
                        bar.update(1)
            for (n, b), values in samples.items():
                ms = float(np.median(values))
                row = {"threads": t, "batch": b, "model": n, "ms_per_scan": ms,
                       "cpu_ms_per_scan": float(np.median(cpu[(n, b)])),
                       "GFLOPs_per_scan": gflops.get(n), "loadavg_1m": os.getloadavg()[0]}
                if n in gflops:
                    row["GFLOP_per_s"] = gflops[n] / (ms / MS_PER_S)
                    row["pct_of_matmul"] = 100.0 * row["GFLOP_per_s"] / ceilings[t]
                    # per CPU-second: robust to other jobs taking the cores (with 2 threads, spin-waits count)
                    row["GFLOP_per_cpu_s"] = gflops[n] / max(row["cpu_ms_per_scan"] / MS_PER_S, 1e-9)
                    row["pct_of_matmul_cpu"] = 100.0 * row["GFLOP_per_cpu_s"] / cpu_ceilings[t]
                rows.append(row)
    finally:
        torch.set_num_threads(before)
    by = {(r["threads"], r["batch"], r["model"]): r for r in rows}
    for r in rows:
        base = by.get((r["threads"], r["batch"], BASELINE))
        r[f"vs_{BASELINE}"] = r["ms_per_scan"] / base["ms_per_scan"] if base else None
        r[f"cpu_vs_{BASELINE}"] = r["cpu_ms_per_scan"] / base["cpu_ms_per_scan"] if base else None
    return {"rows": rows, "matmul_gflops": {str(t): v for t, v in ceilings.items()},
            "matmul_gflops_per_cpu_s": {str(t): v for t, v in cpu_ceilings.items()},
            "points_per_scan_mean": float(np.mean([len(s) for s in scans]))}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", nargs="*", default=list(DEFAULT_MODELS), choices=MODELS)
    parser.add_argument("--batches", nargs="+", type=int, default=list(DEFAULT_BATCHES))
    parser.add_argument("--repeats", type=int, default=DEFAULT_REPEATS)
    parser.add_argument("--threads", type=int, default=DEFAULT_THREADS)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=900)
    parser.add_argument("--training-config", type=Path, action="append", default=[],
                        help="also bench the model of a training config JSON (repeatable), named by its stem")
    parser.add_argument("--no-train-step", action="store_true", help="skip the training-step timing")
    parser.add_argument("--pipeline", action="store_true",
                        help="issue 6 part 1 instead: points -> descriptor for CCTNet, the OT-style net "
                             "and Scan Context at batches 1 8 32 (or --batches) on 1 and 2 threads "
                             "(--pipeline-threads), with GFLOP/s against the measured matmul rate")
    parser.add_argument("--pipeline-threads", nargs="+", type=int, default=list(PIPELINE_THREADS))
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON path (default bench/results/extraction.json)")
    args = parser.parse_args(argv)
    if args.pipeline:
        batches = tuple(args.batches) if args.batches != list(DEFAULT_BATCHES) else PIPELINE_BATCHES
        doc = run_pipeline(batches=batches, threads=tuple(args.pipeline_threads), repeats=args.repeats)
        print(format_table(doc["rows"], ["threads", "batch", "model", "ms_per_scan", "cpu_ms_per_scan",
                                         f"vs_{BASELINE}", f"cpu_vs_{BASELINE}", "GFLOP_per_s",
                                         "pct_of_matmul", "GFLOP_per_cpu_s",
                                         "pct_of_matmul_cpu", "loadavg_1m"]))
        print(f"matmul GFLOP/s by threads: {doc['matmul_gflops']}, per CPU-s: "
              f"{doc['matmul_gflops_per_cpu_s']}")
        path = write_result("extraction_pipeline", {"args": {k: str(v) for k, v in vars(args).items()},
                                                    **doc}, args.out)
        print(f"wrote {path}")
        return
    configs = model_configs(args.height, args.width)
    names = list(args.models)
    for path in args.training_config:
        configs[path.stem] = config_from_training_json(path, args.height, args.width)
        names.append(path.stem)
    rows = run(tuple(names), tuple(args.batches), args.repeats, args.threads, args.height, args.width,
               train_step=not args.no_train_step, configs=configs)
    main_columns = [c for c in rows[0] if not c.endswith(f"_vs_{BASELINE}")]
    print(format_table(rows, main_columns))
    path = write_result("extraction", {"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows},
                        args.out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
