"""PNG plots of the simulator (matplotlib, Agg backend): the world with the trajectory and its revisits,
range images of one frame with and without movables (``sim.compare`` draws the comparison with real scans)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.materials import mid
from sim.plan import SequencePlan, scan_frame
from sim.presets import REVISIT_EXCLUDE_M, REVISIT_RADIUS
from sim.sensor import Lidar
from sim.trajectory import revisits


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _box_polygons(prims) -> np.ndarray:
    cx, cy, hx, hy, yaw = (prims.col(k) for k in ("cx", "cy", "hx", "hy", "yaw"))
    sx = np.array([1, 1, -1, -1])
    sy = np.array([1, -1, -1, 1])
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px = cx[:, None] + sx * hx[:, None] * c - sy * hy[:, None] * s
    py = cy[:, None] + sx * hx[:, None] * s + sy * hy[:, None] * c
    return np.stack([px, py], axis=-1)


def plot_world(plan: SequencePlan, path: Path | str) -> Path:
    """Bird's-eye view: buildings, trees, the trajectory, and revisits (forward vs reverse)."""
    from matplotlib.collections import PolyCollection

    plt = _pyplot()
    town, traj = plan.town, plan.traj
    fig, ax = plt.subplots(figsize=(10, 10), dpi=110)
    for poly in town.graph.polylines:
        ax.plot(poly[:, 0], poly[:, 1], color="0.85", lw=5, solid_capstyle="round", zorder=1)
    boxes = town.scene.boxes
    big = (boxes.col("z1") - boxes.col("z0")) > 3.0
    ax.add_collection(PolyCollection(_box_polygons(boxes.take(np.nonzero(big)[0])), facecolor="0.55",
                                     edgecolor="0.3", lw=0.3, zorder=2))
    small = np.nonzero(~big)[0]
    ax.add_collection(PolyCollection(_box_polygons(boxes.take(small)), facecolor="tab:brown",
                                     edgecolor="none", alpha=0.6, zorder=2))
    sph = town.scene.spheroids
    foliage = sph.material == mid("foliage")
    ax.scatter(sph.col("cx")[foliage], sph.col("cy")[foliage], s=3, color="tab:green", zorder=3,
               label="trees")
    of, rev = revisits(traj.xy, traj.yaw, traj.s, REVISIT_RADIUS, REVISIT_EXCLUDE_M)
    ax.plot(traj.xy[:, 0], traj.xy[:, 1], color="k", lw=0.8, zorder=4, label="trajectory")
    same = (of >= 0) & ~rev
    ax.scatter(traj.xy[same, 0], traj.xy[same, 1], s=6, color="tab:blue", zorder=5,
               label=f"revisit, same direction ({same.mean():.0%})")
    ax.scatter(traj.xy[rev, 0], traj.xy[rev, 1], s=6, color="tab:red", zorder=5,
               label=f"revisit, reverse direction ({rev.mean():.0%})")
    ax.plot(*traj.xy[0], marker="*", color="gold", ms=14, mec="k", zorder=6, label="start")
    pad = 40.0
    ax.set_xlim(traj.xy[:, 0].min() - pad, traj.xy[:, 0].max() + pad)
    ax.set_ylim(traj.xy[:, 1].min() - pad, traj.xy[:, 1].max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"sequence {plan.config.name}: {len(traj)} frames, {traj.s[-1]:.0f} m, "
                 f"legs {'/'.join(traj.leg_kinds)}")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def plot_frame_movables(plan: SequencePlan, lidar: Lidar, i: int, path: Path | str) -> Path:
    """Range image of frame ``i`` with and without the movable objects."""
    from model.range_image import project

    plt = _pyplot()
    with_m, st = scan_frame(plan, lidar, i, with_movables=True)
    without, _ = scan_frame(plan, lidar, i, with_movables=False)
    fig, axes = plt.subplots(2, 1, figsize=(14, 4.6), dpi=110)
    for ax, pts, title in ((axes[0], with_m, f"with movables ({st['movables']} objects, "
                                           f"{st['movable_points']} points on them)"),
                           (axes[1], without, "static world only")):
        img = project(pts, lidar.spec).range
        shown = np.where(img > 0, img, np.nan)
        im = ax.imshow(shown, cmap="viridis", vmin=0, vmax=50, aspect="auto", interpolation="nearest")
        ax.set_title(f"frame {i}: {title}", fontsize=9)
        ax.set_ylabel("row")
    axes[1].set_xlabel("column")
    fig.colorbar(im, ax=axes, label="range [m]", fraction=0.02)
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
