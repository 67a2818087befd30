"""Results of the protocol: one ``MethodResult`` per method, the table, the JSON and the plots."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.evaluation.protocol import EvalConfig
from model.scan_cache import CachedSequence


@dataclass
class MethodResult:
    """Everything one method scored on one evaluation (JSON-friendly via ``summary``)."""

    name: str
    recall_at_1: float
    recall_at_1pct: float
    ar: list[float]
    f1_max: float
    queries_with_match: int
    queries_evaluated: int
    recall_at_1pct_sequence: float = math.nan
    yaw_error_mean_deg: float | None = None
    yaw_error_median_deg: float | None = None
    encode_ms_per_scan: float | None = None
    search_ms_per_query: float | None = None
    pr_precision: list[float] = field(default_factory=list)
    pr_recall: list[float] = field(default_factory=list)
    top1: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        data = asdict(self)
        for key in ("pr_precision", "pr_recall", "top1"):
            data.pop(key)
        return data


MOVABLE_BINS: int = 3


def movable_breakdown(results: list[MethodResult], seq: CachedSequence,
                      bins: int = MOVABLE_BINS) -> dict[str, Any] | None:
    """Recall@1 of each method over query groups of rising movable-object load (simulator sidecar).

    The load of a query is the share of its points that hit movable objects (``movable_points / points``
    of ``sim_meta.json``); the counted queries are split into ``bins`` equal-count groups. None without
    the sidecar.
    """
    frames = seq.meta.get("frames", {}) if seq.meta else {}
    if "movable_points" not in frames or "points" not in frames or not results:
        return None
    load = np.asarray(frames["movable_points"], dtype=np.float64) / np.maximum(
        1.0, np.asarray(frames["points"], dtype=np.float64))
    counted = [r for r in results[0].top1 if r["has_match"]]
    if len(counted) < bins:
        return None
    queries = np.array([r["query"] for r in counted])
    edges = np.quantile(load[queries], np.linspace(0, 1, bins + 1))
    group = np.clip(np.searchsorted(edges, load[queries], side="right") - 1, 0, bins - 1)
    out: dict[str, Any] = {"edges_movable_share": edges.tolist(),
                           "queries": [int((group == g).sum()) for g in range(bins)], "recall_at_1": {}}
    for res in results:
        ok = {r["query"]: r["correct"] for r in res.top1 if r["has_match"]}
        out["recall_at_1"][res.name] = [float(np.mean([ok[q] for q in queries[group == g]]))
                                        if (group == g).any() else float("nan") for g in range(bins)]
    return out


def direction_breakdown(per_sequence: list[list[MethodResult]]) -> dict[str, Any]:
    """Recall@1 of each method over the revisits in the same direction and in reverse
    (``protocol.is_reverse_revisit``), over the counted queries of every given sequence together:
    {"queries": [same, reverse], "recall_at_1": {method: [same, reverse]}} (NaN where there are none)."""
    names = list(dict.fromkeys(r.name for results in per_sequence for r in results))
    first = [results[0] for results in per_sequence if results]
    counted = [r for res in first for r in res.top1 if r["has_match"] and "reverse" in r]
    queries = [sum(not r["reverse"] for r in counted), sum(bool(r["reverse"]) for r in counted)]
    out: dict[str, Any] = {"queries": queries, "recall_at_1": {}}
    for name in names:
        rows = [r for results in per_sequence for res in results if res.name == name for r in res.top1
                if r["has_match"] and "reverse" in r]
        out["recall_at_1"][name] = [float(np.mean([r["correct"] for r in rows if bool(r["reverse"]) == rev]))
                                    if any(bool(r["reverse"]) == rev for r in rows) else math.nan
                                    for rev in (False, True)]
    return out


def format_directions(breakdown: dict[str, Any]) -> str:
    """``direction_breakdown`` as a plain-text table."""
    same, reverse = breakdown["queries"]
    head = f"{'Recall@1 by revisit direction':32s} {'same':>6s} {'reverse':>8s}"
    lines = [head, "-" * len(head), f"{'queries':32s} {same:6d} {reverse:8d}"]
    for name, (a, b) in breakdown["recall_at_1"].items():
        lines.append(f"{name:32s} {a:6.3f} {b:8.3f}")
    return "\n".join(lines)


# Edges (m) of the query groups of ``nearest_frame_breakdown``; the last group is open-ended.
NEAREST_FRAME_EDGES_M: tuple[float, ...] = (0.0, 2.0, 3.0, 4.0, 8.0)


def nearest_frame_breakdown(per_sequence: list[list[MethodResult]],
                            edges_m: tuple[float, ...] = NEAREST_FRAME_EDGES_M) -> dict[str, Any]:
    """Recall@1 of each method over the counted queries grouped by the distance from the query to its nearest
    database frame (``nearest_m`` of the protocol's rows), over every given sequence together.

    Why: a revisit driven in the other lane lies 3-4 m from every earlier frame, so under a 4 m criterion
    only the one frame beside the query counts, while one 1 m from a frame admits its neighbours too; the
    groups tell a descriptor that misses places from one that misses the last metre.
    {"edges_m": edges, "queries": [n per group], "recall_at_1": {method: [per group]}} (None where empty,
    so that the JSON stays strict).
    """
    names = list(dict.fromkeys(r.name for results in per_sequence for r in results))
    bounds = [*edges_m, math.inf]

    def group_of(row: dict[str, Any]) -> int:
        return next(g for g in range(len(edges_m)) if row["nearest_m"] < bounds[g + 1])

    first = [results[0] for results in per_sequence if results]
    counted = [group_of(r) for res in first for r in res.top1 if r["has_match"] and "nearest_m" in r]
    out: dict[str, Any] = {"edges_m": list(edges_m),
                           "queries": [counted.count(g) for g in range(len(edges_m))], "recall_at_1": {}}
    for name in names:
        hits: list[list[bool]] = [[] for _ in edges_m]
        rows = [r for results in per_sequence for res in results if res.name == name for r in res.top1
                if r["has_match"] and "nearest_m" in r]
        for r in rows:
            hits[group_of(r)].append(bool(r["correct"]))
        out["recall_at_1"][name] = [float(np.mean(h)) if h else None for h in hits]
    return out


def format_nearest_frames(breakdown: dict[str, Any]) -> str:
    """``nearest_frame_breakdown`` as a plain-text table (groups without queries left out)."""
    edges = breakdown["edges_m"]
    keep = [g for g, n in enumerate(breakdown["queries"]) if n]
    labels = [f"{edges[g]:g}-{edges[g + 1]:g} m" if g + 1 < len(edges) else f">={edges[g]:g} m" for g in keep]
    head = f"{'Recall@1 by nearest-frame distance':36s} " + " ".join(f"{label:>9s}" for label in labels)
    lines = [head, "-" * len(head),
             f"{'queries':36s} " + " ".join(f"{breakdown['queries'][g]:9d}" for g in keep)]
    for name, values in breakdown["recall_at_1"].items():
        lines.append(f"{name:36s} " + " ".join(f"{values[g]:9.3f}" if values[g] is not None else f"{'-':>9s}"
                                                for g in keep))
    return "\n".join(lines)


def format_table(results: list[MethodResult], title: str = "") -> str:
    """A plain-text table of the headline numbers."""
    head = f"{'method':32s} {'R@1':>6s} {'R@1%':>6s} {'R@1%seq':>7s} {'AR@5':>6s} {'AR@10':>6s} " \
           f"{'F1max':>6s} {'yaw err':>8s} {'queries':>8s}"
    lines = [title, head, "-" * len(head)] if title else [head, "-" * len(head)]
    for r in results:
        yaw = f"{r.yaw_error_mean_deg:7.2f}d" if r.yaw_error_mean_deg is not None else f"{'-':>8s}"
        ar5 = r.ar[4] if len(r.ar) >= 5 else math.nan
        ar10 = r.ar[9] if len(r.ar) >= 10 else math.nan
        lines.append(f"{r.name:32s} {r.recall_at_1:6.3f} {r.recall_at_1pct:6.3f} "
                     f"{r.recall_at_1pct_sequence:7.3f} {ar5:6.3f} {ar10:6.3f} "
                     f"{r.f1_max:6.3f} {yaw} {r.queries_with_match:8d}")
    return "\n".join(lines)


def pooled_rows(per_sequence: list[list[MethodResult]]) -> list[dict[str, Any]]:
    """Each method's Recall@1, Recall@1% and AR@5 over the queries of every sequence together: the mean of the
    sequences' figures weighted by their queries with a match (so a world with 6 revisits counts 6 queries,
    not a third of the table). Methods in the first sequence's order; a method missing from a sequence is
    pooled over the others. F1max is not poolable from the summaries and is left out."""
    names = list(dict.fromkeys(r.name for results in per_sequence for r in results))
    rows = []
    for name in names:
        scored = [r for results in per_sequence for r in results if r.name == name and r.queries_with_match]
        weights = np.array([r.queries_with_match for r in scored], dtype=np.float64)
        total = float(weights.sum())

        def mean(values: list[float], w: np.ndarray = weights, n: float = total) -> float:
            return float(np.dot(w, values) / n) if n else math.nan

        rows.append({"name": name, "queries": int(total), "sequences": len(scored),
                     "recall_at_1": mean([r.recall_at_1 for r in scored]),
                     "recall_at_1pct": mean([r.recall_at_1pct for r in scored]),
                     "ar5": mean([r.ar[4] if len(r.ar) >= 5 else math.nan for r in scored])})
    return rows


def format_pooled(rows: list[dict[str, Any]], title: str = "all sequences, queries pooled") -> str:
    """``pooled_rows`` as a plain-text table."""
    head = f"{'method':32s} {'R@1':>6s} {'R@1%':>6s} {'AR@5':>6s} {'queries':>8s} {'seqs':>5s}"
    lines = [title, head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['name']:32s} {r['recall_at_1']:6.3f} {r['recall_at_1pct']:6.3f} {r['ar5']:6.3f} "
                     f"{r['queries']:8d} {r['sequences']:5d}")
    return "\n".join(lines)


def write_results(results: list[MethodResult], out_dir: Path, config: EvalConfig, extra: dict[str, Any],
                  seq: CachedSequence, title: str) -> dict[str, Path]:
    """Table (txt + json), per-method curves (json) and the PNG plots."""
    from model import plots

    out_dir.mkdir(parents=True, exist_ok=True)
    table = format_table(results, title)
    directions = direction_breakdown([results])
    if directions["queries"][1]:  # only where some revisit runs in reverse
        table += "\n\n" + format_directions(directions)
    nearest = nearest_frame_breakdown([results])
    if sum(nearest["queries"]):
        table += "\n\n" + format_nearest_frames(nearest)
    paths = {"table_txt": out_dir / "results.txt", "table_json": out_dir / "results.json",
             "curves_json": out_dir / "curves.json"}
    paths["table_txt"].write_text(table + "\n")
    paths["table_json"].write_text(json.dumps({"config": asdict(config), **extra, "directions": directions,
                                               "nearest_frame": nearest,
                                               "methods": [r.summary() for r in results]}, indent=2))
    paths["curves_json"].write_text(json.dumps({r.name: {"precision": r.pr_precision, "recall": r.pr_recall,
                                                         "ar": r.ar} for r in results}))
    paths["pr_png"] = plots.pr_curves(results, out_dir / "pr_curves.png", title)
    paths["recall_png"] = plots.recall_curves(results, out_dir / "recall_at_n.png", title)
    # the method with the best Recall@1 (the first on ties): the one whose remaining mistakes are worth a look
    shown = max(results, key=lambda r: -1.0 if np.isnan(r.recall_at_1) else r.recall_at_1)
    paths["trajectory_png"] = plots.trajectory(seq.poses, shown, out_dir / "trajectory.png",
                                               f"{title} - {shown.name} top-1")
    sweep = extra.get("movables")
    if sweep:
        centres = [0.5 * (a + b) for a, b in zip(sweep["edges_movable_share"][:-1],
                                                  sweep["edges_movable_share"][1:], strict=True)]
        paths["movables_png"] = plots.bar_sweep(centres, sweep["recall_at_1"],
                                                out_dir / "recall_vs_movables.png",
                                                "share of the query's points on movable objects",
                                                title=f"Recall@1 vs movable objects {title}".strip())
    return paths


def method_row(table: dict[str, Any], method: str, source: object = "results.json") -> dict[str, Any]:
    """The named method's row of a parsed ``results.json`` (``write_results``); KeyError if it is absent."""
    rows = {m["name"]: m for m in table["methods"]}
    if method not in rows:
        raise KeyError(f"{source}: no method {method!r} (it has {', '.join(map(repr, rows))})")
    return rows[method]
