"""Sustained mixed load: 16 clients for 2 minutes of queries and inserts on one map of a real uvicorn process;
every answer must be a 2xx; latency percentiles per operation and the server's resident memory over time.

Usage::

    python -m bench.load --clients 16 --duration 120 [--warmup 30] [--insert-fraction 0.3] [--checkpoint PATH]

The clients are asyncio tasks in this process (httpx.AsyncClient, one connection each), so their own HTTP
work shares the machine with the service. Each client, back to back, inserts a keyframe (multipart KITTI
``.bin``) with probability ``--insert-fraction``, otherwise queries (k=5). The same load first runs
``--warmup`` seconds unmeasured (errors still count): the server's memory climbs while the encoder meets
ever larger micro-batches (their activations) and the allocator settles, so a drift measured from a
cold start would be warm-up, not a leak. During the measured ``--duration`` the server's RSS
(``/proc/<pid>/status``) is sampled every ``--sample-s`` seconds and its drift reported in MiB per minute
(Theil-Sen slope). The map grows during the run by design (inserts): the service keeps, per keyframe, the
descriptor twice (FAISS and the index's numpy copy, 2 x 256 float32 for the shipped model), its position,
time, id and session in memory, about 2.2 KiB; the column features and range images live in SQLite, on
disk. Each sample also splits the RSS into anonymous, file-backed and shared-memory pages
(``RssAnon`` / ``RssFile`` / ``RssShmem``) and counts the keyframes the map holds (seeded plus acknowledged
inserts), so that the growth can be set against the data; ``/proc/<pid>/smaps`` is summed by kind of
mapping after the warm-up and at the end. ``--malloc-trim`` attaches gdb to the server after the run and
calls glibc's ``malloc_trim(0)``: the RSS it gives back is memory freed by the program but kept by the
allocator (fragmentation), not live data.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, latency_stats, sim_scans, write_result
from service.config import Settings

DEFAULT_CLIENTS = 16
DEFAULT_DURATION_S = 120.0
DEFAULT_INSERT_FRACTION = 0.3
DEFAULT_SEED_KEYFRAMES = 32
DEFAULT_SCANS = 24
DEFAULT_SAMPLE_S = 5.0
DEFAULT_WARMUP_S = 30.0
QUERY_K = 5
REQUEST_TIMEOUT_S = 120.0
MAP_NAME = "load"
MS = 1000.0
KIB_PER_MIB = 1024.0
S_PER_MIN = 60.0
ENVELOPE_WINDOW_S = 60.0  # the lower envelope: the least RSS sample of each window (batch spikes removed)
ARENA_ENV = "MALLOC_ARENA_MAX"  # glibc heap arenas; inherited by the server process
STATUS_FIELDS = ("VmRSS", "RssAnon", "RssFile", "RssShmem")
GDB_TIMEOUT_S = 120.0
QUIET_S = 1.0  # after the warm-up's last answer, before gdb stops the server for malloc_stats


def server_memory_kib(pid: int) -> dict[str, int]:
    """``VmRSS`` and its split into ``RssAnon`` / ``RssFile`` / ``RssShmem`` (KiB, /proc/<pid>/status)."""
    found = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key = line.split(":", 1)[0]
        if key in STATUS_FIELDS:
            found[key] = int(line.split()[1])
    if "VmRSS" not in found:
        raise RuntimeError(f"no VmRSS for pid {pid}")
    return found


def server_rss_kib(pid: int) -> int:
    return server_memory_kib(pid)["VmRSS"]


def smaps_by_kind(pid: int) -> dict[str, float]:
    """RSS (MiB) of the process's mappings summed by kind: ``heap`` (glibc's main arena, brk),
    ``anon`` (anonymous mmaps: the other glibc arenas, large allocations, ONNX Runtime's and FAISS's
    buffers), ``file`` (libraries, the model, SQLite), ``other`` (stack, vdso, ...)."""
    kinds = {"heap": 0, "anon": 0, "file": 0, "other": 0}
    kind = "other"
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        parts = line.split()
        if parts and "-" in parts[0] and len(parts) >= 5 and not parts[0].endswith(":"):
            name = parts[5] if len(parts) > 5 else ""
            kind = ("heap" if name == "[heap]" else "anon" if not name
                    else "file" if name.startswith("/") else "other")
        elif parts and parts[0] == "Rss:":
            kinds[kind] += int(parts[1])
    return {k: round(v / KIB_PER_MIB, 1) for k, v in kinds.items()}


def _gdb_call(pid: int, expression: str) -> subprocess.CompletedProcess[str] | None:
    gdb = shutil.which("gdb")
    if gdb is None:
        return None
    return subprocess.run([gdb, "-p", str(pid), "-batch", "-nx", "-ex", f"call {expression}"],
                          capture_output=True, text=True, timeout=GDB_TIMEOUT_S, check=False)


def malloc_stats(pid: int, log_path: Path) -> dict[str, Any]:
    """glibc's own account (``malloc_stats()``, called in the server through gdb, printed on its stderr,
    which is the service log): the bytes its arenas hold from the system and the bytes in use by live
    allocations, mmapped chunks included (MiB). Python's small-object arenas and anything mmapped
    directly are outside it. Call it while no request is in flight (it takes the arena locks)."""
    size = log_path.stat().st_size if log_path.exists() else 0
    done = _gdb_call(pid, "(void)malloc_stats()")
    if done is None:
        return {"error": "gdb not found"}
    with open(log_path, "rb") as f:
        f.seek(size)
        text = f.read().decode(errors="replace")
    total = text.rpartition("Total (incl. mmap):")[2].splitlines()
    fields = {ln.split("=")[0].strip(): int(ln.split("=")[1]) for ln in total if "=" in ln}
    if "in use bytes" not in fields:
        return {"error": f"no malloc_stats output (gdb rc {done.returncode})"}
    return {"system_mib": round(fields["system bytes"] / KIB_PER_MIB**2, 1),
            "in_use_mib": round(fields["in use bytes"] / KIB_PER_MIB**2, 1),
            "arenas": text.count("Arena ")}


def malloc_trim(pid: int) -> dict[str, Any]:
    """Call glibc's ``malloc_trim(0)`` in the server through gdb; RSS (MiB) before and after."""
    before = server_rss_kib(pid)
    done = _gdb_call(pid, "(int)malloc_trim(0)")
    if done is None:
        return {"error": "gdb not found"}
    after = server_rss_kib(pid)
    return {"rss_before_mib": round(before / KIB_PER_MIB, 1), "rss_after_mib": round(after / KIB_PER_MIB, 1),
            "released_mib": round((before - after) / KIB_PER_MIB, 1), "gdb_rc": done.returncode,
            "returned": "$1 = 1" in done.stdout}


@dataclass
class Tally:
    latencies_ms: dict[str, list[float]] = field(default_factory=lambda: {"query": [], "insert": []})
    errors: list[str] = field(default_factory=list)
    rss: list[tuple[float, int]] = field(default_factory=list)  # (seconds since start, KiB)
    # (seconds since start, RssAnon, RssFile, RssShmem KiB, keyframes in the map)
    memory: list[tuple[float, int, int, int, int]] = field(default_factory=list)
    keyframes_before: int = 0  # in the map when this phase started

    @property
    def keyframes(self) -> int:
        return self.keyframes_before + len(self.latencies_ms["insert"])

    def sample(self, pid: int, t: float) -> None:
        m = server_memory_kib(pid)
        self.rss.append((t, m["VmRSS"]))
        split = (m.get("RssAnon", 0), m.get("RssFile", 0), m.get("RssShmem", 0))
        self.memory.append((t, *split, self.keyframes))


def _insert_form(scan: bytes, i: int) -> tuple[dict, dict]:
    meta = {"pose": {"position": [float(i), 0.0, 0.0]}, "timestamp": float(i), "session_id": "load"}
    return {"scan": ("scan.bin", scan)}, {"meta": json.dumps(meta)}


async def _client(url: str, scans: list[bytes], insert_fraction: float, deadline: float, seed: int,
                  tally: Tally) -> None:
    import httpx

    rng = random.Random(seed)
    async with httpx.AsyncClient(base_url=url, timeout=REQUEST_TIMEOUT_S) as c:
        n = 0
        while time.monotonic() < deadline:
            scan = scans[rng.randrange(len(scans))]
            op = "insert" if rng.random() < insert_fraction else "query"
            start = time.perf_counter()
            try:
                if op == "insert":
                    files, data = _insert_form(scan, seed * 1_000_000 + n)
                    r = await c.post(f"/v1/maps/{MAP_NAME}/keyframes", files=files, data=data)
                else:
                    r = await c.post(f"/v1/maps/{MAP_NAME}/query", files={"scan": ("q.bin", scan)},
                                     data={"meta": json.dumps({"k": QUERY_K})})
            except httpx.HTTPError as exc:
                tally.errors.append(f"{op}: {type(exc).__name__} {exc}")
                continue
            elapsed = (time.perf_counter() - start) * MS
            if r.status_code // 100 != 2:
                tally.errors.append(f"{op}: {r.status_code} {r.text[:200]}")
            else:
                tally.latencies_ms[op].append(elapsed)
            n += 1


async def _monitor(pid: int, start: float, deadline: float, sample_s: float, tally: Tally) -> None:
    from tqdm import tqdm

    total = deadline - start
    with tqdm(total=round(total), unit="s", desc="load") as bar:
        while True:
            now = time.monotonic()
            tally.sample(pid, now - start)
            bar.n = min(round(now - start), bar.total)
            bar.set_postfix(requests=sum(len(v) for v in tally.latencies_ms.values()),
                            errors=len(tally.errors), rss_mib=f"{tally.rss[-1][1] / KIB_PER_MIB:.0f}")
            if now >= deadline:
                return
            await asyncio.sleep(min(sample_s, max(deadline - now, 0.0)))


async def _drive(url: str, pid: int, scans: list[bytes], clients: int, duration_s: float,
                 insert_fraction: float, sample_s: float, keyframes_before: int = 0) -> Tally:
    tally = Tally(keyframes_before=keyframes_before)
    start = time.monotonic()
    deadline = start + duration_s
    tasks = [_client(url, scans, insert_fraction, deadline, i + 1, tally) for i in range(clients)]
    await asyncio.gather(_monitor(pid, start, deadline, sample_s, tally), *tasks)
    tally.sample(pid, time.monotonic() - start)
    return tally


def rss_drift_mib_per_min(rss: list[tuple[float, int]]) -> float:
    """Theil-Sen slope (median of the pairwise slopes) of RSS samples (seconds, KiB), MiB per minute: a
    leak shows as a steady slope, while one transient allocation spike (a batch of large activations,
    freed again) does not tilt it the way it tilts a least-squares fit."""
    slopes = [(k2 - k1) / (t2 - t1) for i, (t1, k1) in enumerate(rss) for t2, k2 in rss[i + 1:] if t2 > t1]
    if not slopes:
        return 0.0
    return float(np.median(slopes) * S_PER_MIN / KIB_PER_MIB)


def lower_envelope(rss: list[tuple[float, int]],
                   window_s: float = ENVELOPE_WINDOW_S) -> list[tuple[float, float]]:
    """(window start s, least RSS MiB in the window): the floor the RSS returns to between batch spikes, the
    figure a leak would raise."""
    floors: dict[int, int] = {}
    for t, k in rss:
        w = int(t // window_s)
        floors[w] = min(k, floors.get(w, k))
    return [(w * window_s, round(k / KIB_PER_MIB, 1)) for w, k in sorted(floors.items())]


def idle_drift_mib_per_min(rss: list[tuple[float, int]]) -> float:
    """RSS growth between the first sample (taken as the load starts, before its requests are under way) and
    the last (taken after every client has stopped), MiB per minute of load. Why: under today's default
    request (re-ranking on) 16 concurrent queries hold tens of MiB each for a moment, so samples taken under
    load swing by +-40 MiB, and even the per-minute floor moved by 30 MiB between minutes of a 6-minute run
    that did not grow (docs/reliability.md). Idle, with the deployment's fixed mmap threshold
    (``service.process.DEPLOYMENT_MALLOC_ENV``), the in-flight blocks are back with the kernel, so what is
    left is what the load kept: new keyframes, caches, leaks."""
    if len(rss) < 2 or rss[-1][0] <= rss[0][0]:
        return 0.0
    (t0, k0), (t1, k1) = rss[0], rss[-1]
    return float((k1 - k0) / KIB_PER_MIB / ((t1 - t0) / S_PER_MIN))


def second_half(rss: list[tuple[float, int]]) -> list[tuple[float, int]]:
    end = rss[-1][0] if rss else 0.0
    return [(t, k) for t, k in rss if t >= end / 2]


def run_load(clients: int = DEFAULT_CLIENTS, duration_s: float = DEFAULT_DURATION_S,
             insert_fraction: float = DEFAULT_INSERT_FRACTION, checkpoint: Path | None = None,
             seed_keyframes: int = DEFAULT_SEED_KEYFRAMES, n_scans: int = DEFAULT_SCANS,
             sample_s: float = DEFAULT_SAMPLE_S, workdir: Path | None = None,
             warmup_s: float = DEFAULT_WARMUP_S, trim: bool = False, stats: bool = False,
             server_env: dict[str, str] | None = None) -> dict[str, Any]:
    """Start a service, seed a map, run the load; return the figures (also what ``main`` writes).
    ``server_env``: variables set for the server process on top of this one's (e.g.
    ``service.process.DEPLOYMENT_MALLOC_ENV``, what the Docker image runs with)."""
    import httpx

    from bench.service_load import ensure_checkpoint
    from service.process import ServiceProcess

    load_start = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(workdir or tmp)
        model, model_note = ensure_checkpoint(checkpoint, root)
        scans = [np.ascontiguousarray(s, dtype="<f4").tobytes() for s in sim_scans(n_scans)]
        with ServiceProcess(root / "data", model, extra_env=server_env) as svc:
            with httpx.Client(base_url=svc.url, timeout=REQUEST_TIMEOUT_S) as c:
                r = c.post("/v1/maps", json={"name": MAP_NAME})
                if r.status_code != 201:
                    raise RuntimeError(f"cannot create the map: {r.status_code} {r.text}")
                for i in range(seed_keyframes):
                    files, data = _insert_form(scans[i % len(scans)], -i - 1)
                    r = c.post(f"/v1/maps/{MAP_NAME}/keyframes", files=files, data=data)
                    if r.status_code != 201:
                        raise RuntimeError(f"cannot seed the map: {r.status_code} {r.text}")
            rss_seeded = server_rss_kib(svc.pid)
            warm = asyncio.run(_drive(svc.url, svc.pid, scans, clients, warmup_s, insert_fraction, sample_s,
                                      seed_keyframes))
            smaps_warm = smaps_by_kind(svc.pid)
            if stats:
                time.sleep(QUIET_S)
            stats_warm = malloc_stats(svc.pid, svc.log_path) if stats else None
            tally = asyncio.run(_drive(svc.url, svc.pid, scans, clients, duration_s, insert_fraction,
                                       sample_s, warm.keyframes))
            tally.errors = warm.errors + tally.errors
            smaps_end = smaps_by_kind(svc.pid)
            with httpx.Client(base_url=svc.url, timeout=REQUEST_TIMEOUT_S) as c:
                keyframes = c.get(f"/v1/maps/{MAP_NAME}").json()["stats"]["keyframes"]
            alive = httpx.get(f"{svc.url}/healthz").status_code == 200
            stats_end = malloc_stats(svc.pid, svc.log_path) if stats else None
            trimmed = malloc_trim(svc.pid) if trim else None
    ops = {op: latency_stats(v).to_dict() for op, v in tally.latencies_ms.items() if v}
    rss_kib = [k for _, k in tally.rss]
    return {
        "config": {"clients": clients, "duration_s": duration_s, "warmup_s": warmup_s,
                   "insert_fraction": insert_fraction,
                   "seed_keyframes": seed_keyframes, "model": model_note, "query_k": QUERY_K,
                   "malloc_arena_max": (server_env or {}).get(ARENA_ENV, os.environ.get(ARENA_ENV)),
                   "malloc_env": {k: v for k, v in sorted({**os.environ, **(server_env or {})}.items())
                                  if k.startswith("MALLOC_") or k == "GLIBC_TUNABLES"},
                   "encoder_backend": Settings().encoder_backend,
                   "onnx_memory_arena": Settings().onnx_memory_arena,
                   "rerank_candidates": getattr(Settings(), "rerank_candidates", None)},
        "load_average_1min": {"start": load_start, "end": os.getloadavg()[0]},
        "requests": sum(len(v) for v in tally.latencies_ms.values()) + len(tally.errors),
        "errors": len(tally.errors), "error_samples": tally.errors[:20],
        "throughput_rps": sum(len(v) for v in tally.latencies_ms.values()) / duration_s,
        "latency": ops,
        "keyframes_after_warmup": warm.keyframes,
        "keyframes_end": keyframes,
        "server_alive_after": alive,
        "rss_mib": {"after_seeding": rss_seeded / KIB_PER_MIB, "after_warmup": rss_kib[0] / KIB_PER_MIB,
                    "max": max(rss_kib) / KIB_PER_MIB, "end": rss_kib[-1] / KIB_PER_MIB,
                    "drift_mib_per_min": rss_drift_mib_per_min(tally.rss),
                    "drift_second_half_mib_per_min": rss_drift_mib_per_min(second_half(tally.rss)),
                    "lower_envelope": lower_envelope(tally.rss),
                    "idle_drift_mib_per_min": idle_drift_mib_per_min(tally.rss),
                    "samples": [(round(t, 1), round(k / KIB_PER_MIB, 1)) for t, k in tally.rss],
                    # (s, RssAnon, RssFile, RssShmem MiB, keyframes in the map)
                    "split_samples": [(round(t, 1), round(a / KIB_PER_MIB, 1), round(f / KIB_PER_MIB, 1),
                                       round(sh / KIB_PER_MIB, 1), n) for t, a, f, sh, n in tally.memory],
                    "smaps_after_warmup": smaps_warm, "smaps_end": smaps_end,
                    "malloc_stats_after_warmup": stats_warm, "malloc_stats_end": stats_end,
                    "malloc_trim": trimmed},
    }


KIB_PER_KEYFRAME = 2.2  # what the service holds in memory per keyframe (module docstring)


def plot_memory(runs: list[tuple[str, dict[str, Any]]], out: Path) -> Path:
    """Two panels: the server's RSS over each measured run (thin: every sample; dots: the per-minute lower
    envelope), and the rise of that envelope above its first minute (solid) next to what the keyframes the
    run added would occupy at ``KIB_PER_KEYFRAME`` (dashed, same colour)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_t, ax_d) = plt.subplots(1, 2, figsize=(13, 4.8))
    for label, r in runs:
        rss = r["rss_mib"]
        line, = ax_t.plot([s[0] / S_PER_MIN for s in rss["samples"]], [s[1] for s in rss["samples"]],
                          lw=0.7, alpha=0.6, label=label)
        colour = line.get_color()
        env = rss["lower_envelope"]
        mid = [(w + ENVELOPE_WINDOW_S / 2) / S_PER_MIN for w, _ in env]
        ax_t.plot(mid, [m for _, m in env], "o-", color=colour, ms=3, lw=1.5)
        short = label.split(":")[0]  # "M: what it ran" -> "M" in this panel's legend
        ax_d.plot(mid, [m - env[0][1] for _, m in env], "o-", color=colour, ms=3, label=f"{short}: RSS")
        split = rss.get("split_samples") or []
        if split:
            first = split[0][4]
            ax_d.plot([s[0] / S_PER_MIN for s in split],
                      [(s[4] - first) * KIB_PER_KEYFRAME / KIB_PER_MIB for s in split], "--", color=colour,
                      lw=1.2, label=f"{short}: keyframes added x {KIB_PER_KEYFRAME} KiB")
    ax_t.set_xlabel("minutes after the warm-up")
    ax_t.set_ylabel("server RSS (MiB)")
    ax_t.set_title("server RSS: a sample every 5 s; dots: least sample of each minute")
    ax_t.legend(fontsize=8)
    ax_t.grid(alpha=0.3)
    ax_d.axhline(0, color="k", lw=0.6)
    ax_d.set_xlabel("minutes after the warm-up")
    ax_d.set_ylabel("MiB above the first minute")
    ax_d.set_title("lower envelope's rise vs the data the map gained")
    ax_d.legend(fontsize=7)
    ax_d.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--clients", type=int, default=DEFAULT_CLIENTS)
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION_S, help="seconds of load")
    p.add_argument("--warmup", type=float, default=DEFAULT_WARMUP_S, help="seconds of unmeasured load first")
    p.add_argument("--insert-fraction", type=float, default=DEFAULT_INSERT_FRACTION)
    p.add_argument("--seed-keyframes", type=int, default=DEFAULT_SEED_KEYFRAMES)
    p.add_argument("--scans", type=int, default=DEFAULT_SCANS, help="distinct simulated scans to send")
    p.add_argument("--sample-s", type=float, default=DEFAULT_SAMPLE_S, help="RSS sampling period")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="model checkpoint (default: the shipped one, else a random full-size CCTNet)")
    p.add_argument("--out", type=Path, default=None, help="JSON result [bench/results/load.json]")
    p.add_argument("--malloc-trim", action="store_true",
                   help="after the run, call malloc_trim(0) in the server (gdb) and record the RSS it frees")
    p.add_argument("--malloc-stats", action="store_true",
                   help="glibc's malloc_stats() in the server (gdb) after the warm-up and at the end")
    p.add_argument("--plot", type=Path, default=None, metavar="PNG",
                   help="run nothing: plot the RSS of the --from results into PNG")
    p.add_argument("--from", dest="sources", nargs="+", default=[], metavar="LABEL=JSON",
                   help="results to plot, each LABEL=path (or a path: its stem is the label)")
    args = p.parse_args(argv)
    if args.plot is not None:
        runs = []
        for src in args.sources:
            label, _, path = src.rpartition("=")
            runs.append((label or Path(path).stem, json.loads(Path(path).read_text())))
        print(f"wrote {plot_memory(runs, args.plot)}")
        return
    from bench.service_load import DEFAULT_CHECKPOINT

    result = run_load(args.clients, args.duration, args.insert_fraction,
                      args.checkpoint or DEFAULT_CHECKPOINT, args.seed_keyframes, args.scans, args.sample_s,
                      warmup_s=args.warmup, trim=args.malloc_trim, stats=args.malloc_stats)
    rows = [{"op": op, **s} for op, s in result["latency"].items()]
    print(format_table(rows, ["op", "n", "mean_ms", "p50_ms", "p99_ms", "min_ms"]))
    rss = result["rss_mib"]
    print(f"requests {result['requests']}, errors {result['errors']}, {result['throughput_rps']:.1f} req/s, "
          f"keyframes at the end {result['keyframes_end']}, server alive {result['server_alive_after']}")
    print(f"server RSS MiB: after seeding {rss['after_seeding']:.1f}, "
          f"after warm-up {rss['after_warmup']:.1f}, max {rss['max']:.1f}, end {rss['end']:.1f}, "
          f"drift {rss['drift_mib_per_min']:+.2f} MiB/min, "
          f"second half {rss['drift_second_half_mib_per_min']:+.2f}")
    print("lower envelope (s, MiB):", rss["lower_envelope"])
    print(f"keyframes after warm-up {result['keyframes_after_warmup']}; smaps MiB after warm-up "
          f"{rss['smaps_after_warmup']}, at the end {rss['smaps_end']}")
    if rss["malloc_stats_end"] is not None:
        print("malloc_stats after warm-up:", rss["malloc_stats_after_warmup"], "at the end:",
              rss["malloc_stats_end"])
    if rss["malloc_trim"] is not None:
        print("malloc_trim(0):", rss["malloc_trim"])
    print(f"wrote {write_result('load', result, args.out)}")


if __name__ == "__main__":
    main()
