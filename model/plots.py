"""PNG plots for training and evaluation (matplotlib, Agg backend; imported lazily by callers)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

FIGSIZE = (6.4, 4.8)
DPI = 120
SMOOTH_WINDOW = 25


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    _pyplot().close(fig)
    return path


def _one_colour_per_curve(ax: Any, curves: int) -> None:
    """Past the length of matplotlib's colour cycle (10 by default), give each curve its own colour from
    tab20 instead of repeating colours."""
    plt = _pyplot()
    if curves > len(plt.rcParams["axes.prop_cycle"]):
        palette = plt.get_cmap("tab20")
        ax.set_prop_cycle(color=list(palette(np.arange(curves) % palette.N)))


def loss_curve(steps: Sequence[int], losses: Sequence[float], path: Path, title: str = "training loss",
               val_steps: Sequence[int] = (), val_recall: Sequence[float] = ()) -> Path:
    """Training loss (raw and moving average) and, on a second axis, validation Recall@1."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE)
    steps_a, loss_a = np.asarray(steps), np.asarray(losses, dtype=np.float64)
    ax.plot(steps_a, loss_a, color="tab:blue", alpha=0.3, lw=0.8, label="loss")
    if len(loss_a) >= SMOOTH_WINDOW:
        kernel = np.ones(SMOOTH_WINDOW) / SMOOTH_WINDOW
        ax.plot(steps_a[SMOOTH_WINDOW - 1:], np.convolve(loss_a, kernel, mode="valid"), color="tab:blue",
                lw=1.8, label=f"loss, mean of {SMOOTH_WINDOW}")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if len(val_steps):
        ax2 = ax.twinx()
        ax2.plot(val_steps, val_recall, "o-", color="tab:red", label="val Recall@1")
        ax2.set_ylabel("validation Recall@1")
        ax2.set_ylim(0, 1)
        h2, l2 = ax2.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax.legend(handles, labels, loc="upper right")
    return _save(fig, path)


def pr_curves(results: Sequence[Any], path: Path, title: str = "") -> Path:
    """Precision-recall curves of several methods (``MethodResult`` objects), F1max in the legend."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE)
    _one_colour_per_curve(ax, len(results))
    for r in results:
        ax.plot(r.pr_recall, r.pr_precision, lw=1.5, label=f"{r.name} (F1max {r.f1_max:.3f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(f"precision-recall {title}".strip())
    ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)


def recall_curves(results: Sequence[Any], path: Path, title: str = "") -> Path:
    """Recall@N for N = 1..top_n of several methods."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE)
    _one_colour_per_curve(ax, len(results))
    for r in results:
        ax.plot(np.arange(1, len(r.ar) + 1), r.ar, "o-", ms=3, lw=1.5, label=r.name)
    ax.set_xlabel("N (top-N candidates)")
    ax.set_ylabel("Recall@N")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(f"Recall@N {title}".strip())
    ax.legend(loc="lower right", fontsize=8)
    return _save(fig, path)


def trajectory(poses: np.ndarray, result: Any, path: Path, title: str = "") -> Path:
    """Bird's-eye trajectory with each counted query's top-1 marked true (green) or false (red)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 7.0))
    xy = np.asarray(poses)[:, :2, 3]
    ax.plot(xy[:, 0], xy[:, 1], color="0.6", lw=0.8, label="trajectory")
    rows = [r for r in result.top1 if r["has_match"]]
    ok = np.array([r["query"] for r in rows if r["correct"]], dtype=np.int64)
    bad = np.array([r["query"] for r in rows if not r["correct"]], dtype=np.int64)
    if len(ok):
        ax.scatter(xy[ok, 0], xy[ok, 1], s=8, color="tab:green", label=f"true top-1 ({len(ok)})", zorder=3)
    if len(bad):
        ax.scatter(xy[bad, 0], xy[bad, 1], s=14, color="tab:red", marker="x",
                   label=f"false top-1 ({len(bad)})", zorder=4)
        for r in rows:
            if not r["correct"]:
                q, m = r["query"], r["match"]
                ax.plot([xy[q, 0], xy[m, 0]], [xy[q, 1], xy[m, 1]], color="tab:red", lw=0.4, alpha=0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def bar_sweep(xs: Sequence[float], series: dict[str, Sequence[float]], path: Path, xlabel: str,
              ylabel: str = "Recall@1", title: str = "") -> Path:
    """Line plot of a metric against a swept parameter (e.g. movable-object density)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=FIGSIZE)
    for name, ys in series.items():
        ax.plot(xs, ys, "o-", label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)
