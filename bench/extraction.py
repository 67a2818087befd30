"""Descriptor extraction cost of CCTNet against the OverlapTransformer-style baseline (and ablations).

Usage::

    python -m bench.extraction                      # full-size models, 64x900, batches 1 and 16
    python -m bench.extraction --batches 1 --repeats 2 --models cctnet
    python -m bench.extraction --models overlap_transformer --training-config configs/cctnet.json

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
import time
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
    from model.cctnet import ARCH_OVERLAP_TRANSFORMER, CCTNetConfig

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
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON path (default bench/results/extraction.json)")
    args = parser.parse_args(argv)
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
