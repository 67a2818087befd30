"""A fleet of concurrent robots against the live service: throughput and latency at 1 and N robots, and,
with ``--before-tree``, the same against another commit's service in the same run.

Usage::

    python -m bench.fleet [--robots 16] [--duration 60] [--keyframes 200] [--request localize|query]
                          [--before-tree PATH] [--rounds 1] [--out PATH]

A real uvicorn process (``service.process``) with the packaged model and the default settings (the default
recogniser profile) holds one map of ``--keyframes`` keyframes of simulated HDL-64E scans, filled as
``bench.recognizer`` fills its map (``--scans`` scans of the ``train`` preset reused cyclically, 1 m apart
along x). Each robot is a thread with its own HTTP connection (``service.client.Client``) that posts, back
to back, for ``--duration`` seconds:

- ``localize`` (default): loop-closure mode, ``add=true``, its own session (``robot-<i>``) and clock,
  re-driving the mapped trajectory from its own starting keyframe, so each scan is a revisit of the map
  (the map grows by every request);
- ``query``: a top-k query of the same scans.

A window counts every request that started before its end; throughput is requests over the time until
the last one answered. 429 answers are counted apart from errors (the bench runs with auth off, where the
service applies no per-key quota, and also sets ``CCTNET_QUOTA_PER_S=0``); any other failure is an error
and makes the exit status 1.

``--before-tree PATH`` starts a second service from another checkout (e.g. ``git worktree add --detach
/tmp/fleet_before b327893``), same model, same scans, its own map filled the same way; the windows
alternate between the two services in ABBA order (1 robot: after, before; N robots: before, after;
``--rounds 2`` repeats the block reversed), so both see comparable load. The robots run in this process,
on the same cores as the services. The milliseconds describe this machine and its load (the 1-minute
load average is recorded per window); the ratios within one run are the figures to compare.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, sim_scans, write_result
from bench.recognizer import MAP_NAME, fill

DEFAULT_ROBOTS = 16
DEFAULT_DURATION_S = 60.0
DEFAULT_KEYFRAMES = 200
DEFAULT_SCANS = 16
DEFAULT_ROUNDS = 1
QUERY_K = 5
CLIENT_TIMEOUT_S = 300.0
WARMUP_REQUESTS = 2
ROBOT_START_STRIDE = 13  # keyframes between the robots' starting points on the mapped trajectory
ROBOT_PERIOD_S = 0.1  # the robots' clock step per scan (a 10 Hz sensor)
ROBOT_CLOCK_START_S = 1.0e6  # robot sessions' timestamps, after every map keyframe's
THROTTLED = 429
NO_QUOTA_ENV = {"CCTNET_QUOTA_PER_S": "0"}
REQUESTS = ("localize", "query")
ROW_KEYS = ("requests", "rps", "p50_ms", "p95_ms", "p99_ms", "errors", "throttled_429", "closures_recorded")


def summarize(latencies_ms: Sequence[float], elapsed_s: float, errors: int = 0, throttled: int = 0
              ) -> dict[str, Any]:
    """One window's figures: answered requests, requests/s over ``elapsed_s``, p50/p95/p99/mean latency
    (ms) of the answered requests, errors and 429s. Raises ValueError when nothing was answered or the
    window has no duration."""
    arr = np.asarray(latencies_ms, dtype=np.float64)
    if arr.size == 0:
        raise ValueError(f"no request answered ({errors} errors, {throttled} throttled)")
    if elapsed_s <= 0:
        raise ValueError(f"elapsed_s must be > 0, got {elapsed_s}")
    p50, p95, p99 = (float(v) for v in np.percentile(arr, [50, 95, 99]))
    return {"requests": int(arr.size), "elapsed_s": float(elapsed_s), "rps": arr.size / elapsed_s,
            "p50_ms": p50, "p95_ms": p95, "p99_ms": p99, "mean_ms": float(arr.mean()),
            "errors": int(errors), "throttled_429": int(throttled)}


def schedule(trees: Sequence[str], robots: Sequence[int], rounds: int) -> list[tuple[str, int]]:
    """The windows in ABBA order: at each robot count the trees in turn, the order reversed from one
    count (and one round) to the next, so neither tree always runs first."""
    out: list[tuple[str, int]] = []
    flip = False
    for _ in range(rounds):
        for n in robots:
            order = list(trees)[::-1] if flip else list(trees)
            out += [(tree, n) for tree in order]
            flip = not flip
    return out


def _request(kind: str, client: Any, rid: int, j: int, scans: list[np.ndarray], keyframes: int
             ) -> Callable[[], Any]:
    """Robot ``rid``'s ``j``-th request: the scan of mapped keyframe ``x`` (posed there)."""
    x = (rid * ROBOT_START_STRIDE + j) % keyframes
    points = scans[x % len(scans)]
    if kind == "query":
        return lambda: client.query(MAP_NAME, points, k=QUERY_K)
    pose = {"position": [float(x), 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    return lambda: client.localize(MAP_NAME, pose, points, k=QUERY_K, add=True,
                                   timestamp=ROBOT_CLOCK_START_S + j * ROBOT_PERIOD_S,
                                   robot_id=f"robot-{rid}", session_id=f"robot-{rid}")


def drive(url: str, kind: str, robots: int, duration_s: float, scans: list[np.ndarray], keyframes: int,
          offset: int = 0) -> dict[str, Any]:
    """``robots`` threads posting ``kind`` requests back to back for ``duration_s``; ``offset`` moves the
    robots' request numbers (and clocks) past earlier windows'."""
    from service.client import ApiError, Client

    latencies: list[float] = []
    timings: list[dict[str, float]] = []
    errors: list[str] = []
    throttled = [0]
    closures = [0]
    lock = threading.Lock()
    t_end = time.perf_counter() + duration_s

    def robot(rid: int) -> None:
        j = offset
        with Client(url, timeout=CLIENT_TIMEOUT_S) as client:
            while time.perf_counter() < t_end:
                call = _request(kind, client, rid, j, scans, keyframes)
                j += 1
                t0 = time.perf_counter()
                try:
                    res = call()
                except ApiError as exc:
                    with lock:
                        if exc.status == THROTTLED:
                            throttled[0] += 1
                        else:
                            errors.append(str(exc)[:200])
                    continue
                except Exception as exc:  # noqa: BLE001 - count and report every failure, keep the load on
                    with lock:
                        errors.append(f"{type(exc).__name__}: {exc}"[:200])
                    continue
                elapsed = (time.perf_counter() - t0) * 1e3
                with lock:
                    latencies.append(elapsed)
                    timings.append(res.timings)
                    closures[0] += len(res.closures)

    load_start = os.getloadavg()[0]
    t_start = time.perf_counter()
    threads = [threading.Thread(target=robot, args=(r,), daemon=True) for r in range(robots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out = summarize(latencies, time.perf_counter() - t_start, len(errors), throttled[0])
    keys = sorted({k for t in timings for k in t})
    out["server_timings_median_ms"] = {k: float(np.median([t[k] for t in timings if k in t])) for k in keys}
    out["closures_recorded"] = closures[0]  # localize: the requests whose scan verified against the map
    out["first_errors"] = errors[:3]
    out["loadavg_1m"] = [load_start, os.getloadavg()[0]]
    return out


def _commit(tree: Path) -> str:
    try:
        return subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _warm(url: str, kind: str, scans: list[np.ndarray], keyframes: int) -> None:
    """A few untimed requests of the bench's own kind (first-call costs: caches, thread pools)."""
    from service.client import Client

    with Client(url, timeout=CLIENT_TIMEOUT_S) as client:
        for j in range(WARMUP_REQUESTS):
            _request(kind, client, 0, j, scans, keyframes)()


def ratios(windows: dict[str, dict[int, list[dict[str, Any]]]], robots: int) -> dict[str, float]:
    """Mean rps and p95 per (tree, robot count) over its windows, and the ratios: N robots over 1 per
    tree, after over before per robot count."""
    mean = {(tree, n): {k: float(np.mean([w[k] for w in ws])) for k in ("rps", "p50_ms", "p95_ms")}
            for tree, by_n in windows.items() for n, ws in by_n.items()}
    out: dict[str, float] = {}
    for tree in windows:
        out[f"{tree}_rps_{robots}_over_1"] = mean[(tree, robots)]["rps"] / mean[(tree, 1)]["rps"]
        out[f"{tree}_p95_{robots}_over_1"] = mean[(tree, robots)]["p95_ms"] / mean[(tree, 1)]["p95_ms"]
    if "before" in windows:
        for n in (1, robots):
            out[f"rps_after_over_before_{n}"] = mean[("after", n)]["rps"] / mean[("before", n)]["rps"]
            out[f"p95_after_over_before_{n}"] = mean[("after", n)]["p95_ms"] / mean[("before", n)]["p95_ms"]
    return out


def run(robots: int = DEFAULT_ROBOTS, duration_s: float = DEFAULT_DURATION_S,
        keyframes: int = DEFAULT_KEYFRAMES, n_scans: int = DEFAULT_SCANS, kind: str = "localize",
        before_tree: Path | None = None, rounds: int = DEFAULT_ROUNDS, out: Path | None = None,
        checkpoint: Path | None = None) -> dict[str, Any]:
    from model import PACKAGED_CHECKPOINT
    from model.checkpoint import load_model
    from service.process import ServiceProcess

    if kind not in REQUESTS:
        raise ValueError(f"request must be one of {REQUESTS}, got {kind!r}")
    if robots < 2:
        raise ValueError(f"robots must be >= 2 (1 robot is the baseline), got {robots}")
    checkpoint = checkpoint or PACKAGED_CHECKPOINT
    scans = sim_scans(n_scans, preset="train")
    spec = load_model(checkpoint).spec
    here = Path(__file__).resolve().parent.parent
    trees = {"after": here} | ({"before": before_tree.resolve()} if before_tree is not None else {})
    windows: dict[str, dict[int, list[dict[str, Any]]]] = {t: {1: [], robots: []} for t in trees}
    order: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        urls: dict[str, str] = {}
        for name, root in trees.items():
            svc = stack.enter_context(ServiceProcess(Path(tmp) / name, checkpoint, extra_env=NO_QUOTA_ENV,
                                                     source_root=root))
            t0 = time.perf_counter()
            fill(svc.url, spec, scans, keyframes)
            print(f"{name} ({_commit(root)}): filled {keyframes} keyframes in "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
            _warm(svc.url, kind, scans, keyframes)
            urls[name] = svc.url
        offset = WARMUP_REQUESTS
        for tree, n in schedule(list(trees), (1, robots), rounds):
            w = drive(urls[tree], kind, n, duration_s, scans, keyframes, offset)
            offset += w["requests"] + w["errors"] + w["throttled_429"]  # later windows' clocks run on
            windows[tree][n].append(w)
            order.append({"tree": tree, "robots": n, **{k: w[k] for k in ROW_KEYS},
                          "load_1m": w["loadavg_1m"][1]})
            print(format_table(order[-1:]), flush=True)
    summary = ratios(windows, robots)
    doc = {"config": {"robots": robots, "duration_s": duration_s, "keyframes": keyframes, "scans": n_scans,
                      "request": kind, "k": QUERY_K, "rounds": rounds, "checkpoint": str(checkpoint),
                      "trees": {t: {"path": str(p), "commit": _commit(p)} for t, p in trees.items()},
                      "points_per_scan_mean": float(np.mean([len(s) for s in scans]))},
           "windows": windows, "order": order, "ratios": summary}
    path = write_result("fleet", doc, out)
    print(format_table(order))
    print(format_table([{"ratio": k, "value": v} for k, v in summary.items()]))
    errors = sum(w["errors"] for by_n in windows.values() for ws in by_n.values() for w in ws)
    print(f"errors {errors}, 429s {sum(r['throttled_429'] for r in order)}; wrote {path}")
    if errors:
        raise SystemExit(1)
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robots", type=int, default=DEFAULT_ROBOTS)
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="seconds per window")
    p.add_argument("--keyframes", type=int, default=DEFAULT_KEYFRAMES)
    p.add_argument("--scans", type=int, default=DEFAULT_SCANS)
    p.add_argument("--request", choices=REQUESTS, default="localize")
    p.add_argument("--before-tree", type=Path, default=None,
                   help="another checkout whose service is measured alongside, windows alternating")
    p.add_argument("--rounds", type=int, default=DEFAULT_ROUNDS)
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    run(args.robots, args.duration, args.keyframes, args.scans, args.request, args.before_tree, args.rounds,
        args.out)


if __name__ == "__main__":
    main()
