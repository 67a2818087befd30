"""``cctnet demo``: the service on a temporary store, a simulated robot driving the demo town with revisits.

Every frame goes through ``localize`` (query, then add) as a SLAM front end would call it, excluding the
robot's own recent past (the frames driven in the last ``revisit_exclude_m`` metres). On frames the
simulator marks as revisits the top hit counts as correct when it lies within ``revisit_radius_m`` of
the query. Prints recall@1, similarity / overlap estimate / yaw of the hits against the ground-truth
relative heading, latency (with the re-ranking stage's ``rerank_ms``), and writes a plot of the trajectory
with the detected loops and a CSV of every localize call (``demo_steps.csv``: query and hit frame, distance,
scores, yaw, timings), so two runs under different settings can be compared scan by scan.
``CCTNET_RERANK_CANDIDATES=0`` in the environment runs it in descriptor order.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from service.config import DEFAULT_MODEL_PATH

SIM_PRESET = "demo"
MAP_NAME = "demo-town"
SESSION = "demo-drive"
PLOT_NAME = "demo_loops.png"
STEPS_NAME = "demo_steps.csv"
PLOT_DPI = 130
FULL_TURN_DEG = 360.0
MS = 1000.0


@dataclass
class Step:
    frame: int
    revisit: bool
    hit_frame: int | None
    similarity: float
    overlap: float
    yaw_deg: float
    yaw_true_deg: float
    distance_m: float
    rtt_ms: float
    encode_ms: float
    search_ms: float
    rerank_ms: float
    ranking: str


def _wrap(deg: float) -> float:
    w = (deg + 180.0) % FULL_TURN_DEG - 180.0
    return 180.0 if w == -180.0 else w


def _heading(pose: np.ndarray) -> float:
    return math.degrees(math.atan2(pose[1, 0], pose[0, 0]))


def _untrained_checkpoint(path: Path) -> Path:
    import torch

    from model.cctnet import CCTNetConfig, build_model
    from model.checkpoint import save_checkpoint
    from model.range_image import PRESETS

    torch.manual_seed(0)
    save_checkpoint(path, build_model(CCTNetConfig()), PRESETS["HDL-64E"], {"name": "untrained"})
    return path


def _simulate(sim_root: Path, seed: int, preset: str) -> Path:
    from sim.generate import generate_preset

    seq_dir = sim_root / "sequences" / "00"
    if not (seq_dir / "sim_meta.json").is_file():
        print(f"simulating the '{preset}' town (seed {seed}) into {sim_root} ...")
        generate_preset(preset, seed, sim_root, show_progress=True)
    return seq_dir


def run_demo(
    out_dir: str | Path = "demo_out",
    model_path: str | Path | None = None,
    seed: int = 0,
    preset: str = SIM_PRESET,
) -> dict:
    """Run the whole demo; returns the summary numbers it printed. ``preset`` is a simulator preset."""
    from tqdm import tqdm

    from model.datasets import KittiSequence
    from service.client import Client
    from service.process import ServiceProcess

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = Path(model_path) if model_path else DEFAULT_MODEL_PATH
    if not model.is_file():
        print(
            f"WARNING: no trained checkpoint at {model}; using an UNTRAINED network, so recall is chance "
            "level. Train one (cctnet train) or pass --model."
        )
        model = _untrained_checkpoint(out / "untrained.pt")
    seq = KittiSequence(_simulate(out / f"sim_{preset}_seed{seed}", seed, preset))
    meta = seq.meta or {}
    revisit_of = np.asarray(meta["frames"]["revisit_of"])
    radius = float(meta["revisit_radius_m"])
    xy = seq.poses[:, :2, 3]
    step_m = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    speed = float(np.median(step_m / np.maximum(np.diff(seq.times), 1e-9)))
    exclude_s = float(meta["revisit_exclude_m"]) / max(speed, 1e-6)

    steps: list[Step] = []
    with (
        tempfile.TemporaryDirectory() as tmp,
        ServiceProcess(Path(tmp) / "data", model) as svc,
        Client(svc.url) as client,
    ):
        info = client.model_info()
        print(
            f"service up at {svc.url}: model {info['name']} {info['version']} ({info['checksum'][:12]}), "
            f"input {info['input_height']}x{info['input_width']}, {info['descriptor_dim']}-d descriptors"
        )
        client.create_map(MAP_NAME, description="simulated demo town")
        for i in tqdm(range(len(seq)), desc="robot drive", unit="scan"):
            frame = seq[i]
            t0 = time.perf_counter()
            res = client.localize(
                MAP_NAME,
                frame.pose,
                frame.points,
                k=1,
                timestamp=frame.timestamp,
                session_id=SESSION,
                filters={"exclude_session_within_s": exclude_s},
                metadata={"frame": i},
            )
            rtt = (time.perf_counter() - t0) * MS
            hit = res.hits[0] if res.hits else None
            hit_frame = int(hit.metadata["frame"]) if hit else None
            steps.append(
                Step(
                    frame=i,
                    revisit=bool(revisit_of[i] >= 0),
                    hit_frame=hit_frame,
                    similarity=hit.similarity if hit else float("nan"),
                    overlap=float("nan") if hit is None or hit.overlap_estimate is None
                    else hit.overlap_estimate,
                    yaw_deg=hit.yaw_deg if hit else float("nan"),
                    yaw_true_deg=_wrap(_heading(seq.poses[hit_frame]) - _heading(frame.pose))
                    if hit
                    else float("nan"),
                    distance_m=float(np.linalg.norm(xy[hit_frame] - xy[i])) if hit else float("inf"),
                    rtt_ms=rtt,
                    encode_ms=res.timings["encode_ms"],
                    search_ms=res.timings["search_ms"],
                    rerank_ms=res.timings.get("rerank_ms", 0.0),
                    ranking=res.ranking,
                )
            )
        stored = client.get_map(MAP_NAME).keyframes
    summary = _report(steps, radius, exclude_s, stored)
    _plot(steps, xy, radius, summary, out / PLOT_NAME)
    _write_steps(steps, out / STEPS_NAME)
    print(f"plot: {out / PLOT_NAME}; every scan: {out / STEPS_NAME}")
    return summary


def _report(steps: list[Step], radius: float, exclude_s: float, stored: int) -> dict:
    rev = [s for s in steps if s.revisit]
    correct = [s for s in rev if s.distance_m <= radius]
    yaw_err = np.array([abs(_wrap(s.yaw_deg - s.yaw_true_deg)) for s in correct])
    rtt = np.array([s.rtt_ms for s in steps])
    enc = np.array([s.encode_ms for s in steps])
    srch = np.array([s.search_ms for s in steps])
    reranked = np.array([s.rerank_ms for s in steps if s.ranking == "range_alignment"])
    other = [s.similarity for s in steps if not s.revisit and s.hit_frame is not None]
    summary = {
        "frames": len(steps),
        "keyframes": stored,
        "revisits": len(rev),
        "recall_at_1": len(correct) / len(rev) if rev else float("nan"),
        "sim_correct": float(np.mean([s.similarity for s in correct])) if correct else float("nan"),
        "sim_wrong": float(np.mean([s.similarity for s in rev if s not in correct]))
        if len(correct) < len(rev)
        else float("nan"),
        "sim_no_revisit": float(np.mean(other)) if other else float("nan"),
        "yaw_err_median_deg": float(np.median(yaw_err)) if len(yaw_err) else float("nan"),
        "rtt_p50_ms": float(np.percentile(rtt, 50)),
        "rtt_p95_ms": float(np.percentile(rtt, 95)),
        "encode_p50_ms": float(np.percentile(enc, 50)),
        "search_p50_ms": float(np.percentile(srch, 50)),
        "reranked": len(reranked),
        "rerank_p50_ms": float(np.percentile(reranked, 50)) if len(reranked) else float("nan"),
    }
    print(
        f"\n{summary['frames']} scans driven, {stored} keyframes stored; own-past exclusion {exclude_s:.0f} s"
    )
    print(
        f"revisit queries: {len(rev)}; recall@1 (top hit within {radius:g} m): "
        f"{len(correct)}/{len(rev)} = {summary['recall_at_1']:.1%}"
    )
    print(
        f"mean similarity of the top hit: correct {summary['sim_correct']:.3f}, "
        f"wrong {summary['sim_wrong']:.3f}, on non-revisit frames {summary['sim_no_revisit']:.3f}"
    )
    print(
        "relative yaw of correct hits vs ground truth: median |error| "
        f"{summary['yaw_err_median_deg']:.2f} deg"
    )
    print(
        f"latency per localize call: p50 {summary['rtt_p50_ms']:.1f} ms, "
        f"p95 {summary['rtt_p95_ms']:.1f} ms (server: encode p50 {summary['encode_p50_ms']:.1f} ms, "
        f"search p50 {summary['search_p50_ms']:.2f} ms)"
    )
    print(
        f"re-ranked by range-image alignment: {summary['reranked']}/{len(steps)} queries"
        + (f", rerank p50 {summary['rerank_p50_ms']:.2f} ms" if len(reranked) else "")
    )
    print(
        "\nsample hits on revisits "
        "(frame -> keyframe frame, distance, similarity, overlap est., yaw vs truth):"
    )
    for s in rev[:: max(1, len(rev) // 8)][:8]:
        print(
            f"  {s.frame:4d} -> {s.hit_frame!s:>4}  {s.distance_m:6.1f} m  sim {s.similarity:.3f}  "
            f"over {s.overlap:.3f}  yaw {s.yaw_deg:7.1f} / {s.yaw_true_deg:7.1f} deg"
        )
    return summary


def _write_steps(steps: list[Step], path: Path) -> None:
    """One CSV row per localize call, the columns of ``Step`` (an empty hit frame where there was no hit)."""
    import csv
    from dataclasses import asdict, fields

    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[field.name for field in fields(Step)])
        writer.writeheader()
        for step in steps:
            writer.writerow({k: ("" if v is None else v) for k, v in asdict(step).items()})


def _plot(steps: list[Step], xy: np.ndarray, radius: float, summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 7))
    ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=1.2, label="trajectory", zorder=1)
    ok = [s for s in steps if s.revisit and s.distance_m <= radius]
    bad = [s for s in steps if s.revisit and s.distance_m > radius and s.hit_frame is not None]
    for group, colour in ((ok, "tab:green"), (bad, "tab:red")):
        for s in group:
            a, b = xy[s.frame], xy[s.hit_frame]
            ax.plot([a[0], b[0]], [a[1], b[1]], color=colour, lw=0.6, alpha=0.5, zorder=2)
    if ok:
        ax.scatter(
            *xy[[s.frame for s in ok]].T, s=10, color="tab:green", label=f"correct loop ({len(ok)})", zorder=3
        )
    if bad:
        ax.scatter(
            *xy[[s.frame for s in bad]].T,
            s=14,
            color="tab:red",
            marker="x",
            label=f"wrong match ({len(bad)})",
            zorder=3,
        )
    ax.scatter(*xy[0], s=60, color="k", marker="^", label="start", zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(
        f"demo town: loop closures through the service\nrecall@1 {summary['recall_at_1']:.1%} on "
        f"{summary['revisits']} revisits, p50 latency {summary['rtt_p50_ms']:.0f} ms"
    )
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=PLOT_DPI)
    plt.close(fig)
