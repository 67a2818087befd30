"""Helpers shared by the bench scripts: timing, percentiles, table printing, JSON results, machine info.

Every bench script records the machine's load next to its numbers, because the two cores of the
development machine are shared with a training run; ratios measured within one run are the figures
to trust, absolute milliseconds only describe that run.
"""

from __future__ import annotations

import json
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

RESULTS_DIR = Path(__file__).resolve().parent / "results"
NS_PER_MS = 1e6
BYTES_PER_MIB = 1024 * 1024


@dataclass(frozen=True)
class LatencyStats:
    """Summary of a set of latencies in milliseconds."""

    n: int
    mean_ms: float
    p50_ms: float
    p99_ms: float
    min_ms: float

    def to_dict(self) -> dict[str, float]:
        return {"n": self.n, "mean_ms": self.mean_ms, "p50_ms": self.p50_ms,
                "p99_ms": self.p99_ms, "min_ms": self.min_ms}


def latency_stats(samples_ms: Sequence[float] | np.ndarray) -> LatencyStats:
    """p50/p99/mean/min of latencies given in milliseconds (raises ValueError on an empty set)."""
    arr = np.asarray(samples_ms, dtype=np.float64)
    if arr.size == 0:
        raise ValueError("no latency samples")
    return LatencyStats(n=int(arr.size), mean_ms=float(arr.mean()), p50_ms=float(np.percentile(arr, 50)),
                        p99_ms=float(np.percentile(arr, 99)), min_ms=float(arr.min()))


def time_calls(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> list[float]:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times; return each call's wall time in ms."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        fn()
        out.append((time.perf_counter_ns() - t0) / NS_PER_MS)
    return out


def machine_info() -> dict[str, Any]:
    """What the numbers were measured on, including the load at the moment of the call."""
    info: dict[str, Any] = {
        "timestamp_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": _cpu_model(),
        "logical_cpus": os.cpu_count(),
        "loadavg_1_5_15": list(os.getloadavg()),
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    try:
        import faiss

        info["faiss"] = faiss.__version__
    except ImportError:
        pass
    return info


def _cpu_model() -> str:
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor()


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """Plain-text table of ``rows`` (dicts); floats get 4 significant digits."""
    if not rows:
        return "(no rows)"
    cols = list(columns) if columns is not None else list(rows[0].keys())

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    cells = [[cell(r.get(c)) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def write_result(name: str, payload: dict[str, Any], out: Path | None = None) -> Path:
    """Write ``payload`` plus machine info as JSON to ``out`` (default ``bench/results/<name>.json``)."""
    path = out if out is not None else RESULTS_DIR / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"bench": name, "machine": machine_info(), **payload}
    path.write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")
    return path


def rss_mib() -> float:
    """Resident set size of this process in MiB (Linux /proc; 0.0 where unavailable)."""
    status = Path("/proc/self/status")
    if not status.exists():
        return 0.0
    for line in status.read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024 / BYTES_PER_MIB
    return 0.0


def sim_scans(n: int, seed: int = 0, preset: str = "tiny") -> list[np.ndarray]:
    """``n`` simulated 64-beam scans ((N, 4) float32 each), spread along the preset's first sequence.

    Real-looking input for timing and for numerical comparisons (empty pixels, range spread), without
    needing a dataset on disk. Returns the sensor's LidarSpec alongside via ``sim_spec``.
    """
    from sim.plan import plan_sequence, scan_frame
    from sim.presets import get_sim_preset
    from sim.sensor import Lidar

    if n < 1:
        raise ValueError(f"need at least one scan, got {n}")
    cfg = get_sim_preset(preset)[0]
    plan = plan_sequence(cfg, seed)
    lidar = Lidar(cfg.sensor)
    frames = np.linspace(0, len(plan.traj) - 1, n).round().astype(int)
    return [scan_frame(plan, lidar, int(i))[0] for i in frames]


def sim_spec(preset: str = "tiny") -> Any:
    """The LidarSpec of the simulator preset's sensor (what ``sim_scans`` produces)."""
    from sim.presets import get_sim_preset

    return get_sim_preset(preset)[0].sensor.spec()


MATMUL_SIZE = 1024  # square fp32 matmul used to measure the machine's practical compute ceiling


def matmul_gflops(threads: int, size: int = MATMUL_SIZE, repeats: int = 5,
                  cpu_time: bool = False) -> float:
    """Best-of-``repeats`` GFLOP/s of a ``size`` x ``size`` fp32 torch matmul on ``threads`` threads.

    2 * size**3 FLOPs per product (one multiply and one add per multiply-accumulate), the same counting
    as ``torch.utils.flop_counter``. The best, not the median, estimates the ceiling under shared load.
    With ``cpu_time`` the rate is per second of this process's CPU time instead of wall time: on a
    machine shared with other jobs that is the compute rate of the cores while they run this work.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        gen = torch.Generator().manual_seed(0)
        a = torch.rand(size, size, generator=gen)
        b = torch.rand(size, size, generator=gen)
        torch.mm(a, b)  # warm-up
        best_s = math.inf
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            torch.mm(a, b)
            elapsed = time.process_time() - c0 if cpu_time else time.perf_counter() - t0
            best_s = min(best_s, elapsed)
    finally:
        torch.set_num_threads(before)
    return 2.0 * size**3 / max(best_s, 1e-9) / 1e9
