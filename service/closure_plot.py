"""The plot of ``cctnet replay``: the trajectory from above with each loop closure as a line between the two
places, or, without poses, the closures on a time-against-time chart."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from service.pose_graph import Closure

DPI = 120
FIG_SIZE = (7.0, 6.0)
CLOSURE_COLOUR = "tab:red"
TRAJECTORY_COLOUR = "tab:blue"
SCAN_CMAP = "viridis"
SCAN_MARKER = 9.0
CLOSURE_RING = 9.0


def plot_closures(closures: Sequence[Closure], path: Path, *, title: str = "",
                  trajectory: Sequence[np.ndarray] | None = None,
                  keyframe_xy: dict[int, np.ndarray] | None = None,
                  stamps: dict[int, float] | None = None) -> Path:
    """Write the PNG. ``trajectory``: the scans' x, y in order (None when the poses are unknown);
    ``keyframe_xy``: x, y of every keyframe a closure names; ``stamps``: the replayed keyframes' times."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=FIG_SIZE)
    if trajectory is not None and keyframe_xy is not None:
        xy = np.asarray(trajectory, dtype=np.float64).reshape(-1, 2)
        ax.plot(xy[:, 0], xy[:, 1], "-", color=TRAJECTORY_COLOUR, lw=0.8, alpha=0.6, label="trajectory")
        points = ax.scatter(xy[:, 0], xy[:, 1], c=np.arange(len(xy)), cmap=SCAN_CMAP, s=SCAN_MARKER, zorder=2)
        fig.colorbar(points, ax=ax, label="scan (order sent)", shrink=0.8)
        if len(xy):
            ax.plot(*xy[0], "s", color="black", label="start")
        for i, c in enumerate(closures):
            a, b = keyframe_xy[c.keyframe_id], keyframe_xy[c.query_id]
            # a closure of a revisit is often shorter than a marker: the rings show where each one is
            ax.plot([a[0], b[0]], [a[1], b[1]], "-", color=CLOSURE_COLOUR, lw=2.0, zorder=3)
            ax.plot(*b, "o", mfc="none", mec=CLOSURE_COLOUR, ms=CLOSURE_RING, mew=1.5, zorder=3,
                    label="loop closure (query, line to its keyframe)" if i == 0 else None)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
    else:
        t0 = min((stamps or {0: 0.0}).values(), default=0.0)
        q = [c.query_stamp - t0 for c in closures]
        k = [c.keyframe_stamp - t0 for c in closures]
        ax.plot(q, k, "o", color=CLOSURE_COLOUR, label="loop closure")
        end = max([*(s - t0 for s in (stamps or {}).values()), 1.0])
        ax.plot([0, end], [0, end], ":", color="grey", lw=0.8)
        ax.set_xlabel("query time (s from the first scan)")
        ax.set_ylabel("matched keyframe's time (s)")
    ax.set_title(title or f"{len(closures)} loop closures")
    ax.legend(loc="best", fontsize="small")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path
