"""Simulated against real LiDAR: one figure and one table of per-scan statistics.

    python -m sim.compare --png docs/sim_vs_real.png [--frames 8] [--seed 0] [--shared ../shared]

Groups: the real HDL-64E street ``../shared/data/real/kitti_raw_0005`` against the realistic HDL-64E sim
(``kitti_like``) and the benchmark sim the shipped model was trained on (``test``); the real OS0-64 recording
``../shared/data/real/os0_loop`` against the realistic OS0-64 sim (``os0_like``, at the recording's
2048-column mode). ``--frames`` scans evenly spread over each real recording and each sim sequence. Every
scan is also turned into the model's canonical input (HDL-64E 64 x 900, ``model.canonical``): fill and
empty rows are counted there. Prints a Markdown table (mean [min, max] over the frames) and writes the PNG:
one canonical range image per source, the per-row fill and the range histograms.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

# Rows filled below this share count as empty rows (ring structure).
EMPTY_ROW_SHARE: float = 0.05
OS0_RECORDING_COLUMNS: int = 2048
RANGE_BINS = np.linspace(0.0, 80.0, 81)


@dataclass
class Source:
    """One column of the comparison: a name, the sensor geometry and its scans (N, 4)."""

    name: str
    sensor: str
    scans: list[np.ndarray]


def real_scans(folder: Path, frames: int) -> list[np.ndarray]:
    """``frames`` scans evenly spread over a packed real recording (see ../shared/data/real/README.md)."""
    files = sorted(folder.glob("*.npz"))
    if not files:
        raise FileNotFoundError(f"no scans under {folder}")
    out = []
    for k in np.linspace(0, len(files) - 1, frames).round().astype(int):
        z = np.load(files[k])
        out.append(np.concatenate([z["xyz_cm"].astype(np.float32) / 100.0,
                                   z["intensity"].astype(np.float32)[:, None]], axis=1))
    return out


def sim_scans(preset: str, seed: int, frames: int, columns: int | None = None) -> list[np.ndarray]:
    """``frames`` scans evenly spread over the first sequence of a sim preset."""
    from sim.plan import plan_sequence, scan_frame
    from sim.presets import get_sim_preset
    from sim.sensor import Lidar

    cfg = get_sim_preset(preset)[0]
    if columns is not None:
        cfg = replace(cfg, sensor=replace(cfg.sensor, columns=columns))
    plan = plan_sequence(cfg, seed)
    lidar = Lidar(cfg.sensor)
    ids = np.linspace(0, len(plan.traj) - 1, frames).round().astype(int)
    return [scan_frame(plan, lidar, int(i))[0] for i in ids]


def canonical(points: np.ndarray, sensor: str) -> np.ndarray:
    from model.canonical import canonical_range_image
    from model.range_image import get_preset

    return canonical_range_image(points, get_preset(sensor), get_preset("HDL-64E"))


def scan_stats(points: np.ndarray, sensor: str) -> dict[str, float]:
    """Per-scan statistics; fill and empty rows on the canonical 64 x 900 image."""
    from model.range_image import get_preset, range_image

    r = np.linalg.norm(points[:, :3], axis=1)
    img = canonical(points, sensor)
    straight = range_image(points, get_preset("HDL-64E"))
    intensity = points[:, 3]
    top = float(np.percentile(intensity, 99)) or 1.0
    return {"points": float(len(points)), "range_median": float(np.median(r)),
            "range_p95": float(np.percentile(r, 95)), "fill": float((img > 0).mean()),
            "empty_rows": float(((img > 0).mean(axis=1) < EMPTY_ROW_SHARE).mean()),
            "fill_straight": float((straight > 0).mean()),
            "intensity_median_rel": float(np.median(intensity) / top),
            "intensity_zero": float((intensity == 0).mean())}


STAT_LABELS: dict[str, str] = {
    "points": "points per scan",
    "range_median": "median range (m)",
    "range_p95": "p95 range (m)",
    "fill": "filled pixels, canonical 64x900",
    "empty_rows": "empty-row share (< 5 % filled), canonical",
    "fill_straight": "filled pixels, points projected straight into HDL-64E rows",
    "intensity_median_rel": "intensity median / the scan's p99",
    "intensity_zero": "intensity exactly 0",
}


def table(sources: list[Source]) -> str:
    """Markdown table: one row per statistic, one column per source (mean [min, max] over its scans)."""
    stats = {s.name: [scan_stats(p, s.sensor) for p in s.scans] for s in sources}
    lines = ["| | " + " | ".join(f"{s.name} ({len(s.scans)} scans)" for s in sources) + " |",
             "|---|" + "---|" * len(sources)]
    for key, label in STAT_LABELS.items():
        cells = []
        for s in sources:
            col = np.array([st[key] for st in stats[s.name]])
            fmt = "{:,.0f}" if key == "points" else "{:.1f}" if key.startswith("range") else "{:.3f}"
            cells.append(f"{fmt.format(col.mean())} [{fmt.format(col.min())}, {fmt.format(col.max())}]")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(groups: list[list[Source]], path: Path | str) -> None:
    """One canonical range image per source (its middle scan), per-row fill and range histograms."""
    from sim.plots import _pyplot

    plt = _pyplot()
    sources = [s for g in groups for s in g]
    fig = plt.figure(figsize=(13, 2.0 * len(sources) + 3.2), dpi=72)
    grid = fig.add_gridspec(len(sources) + 1, 2 * len(groups), height_ratios=[1.0] * len(sources) + [2.0])
    for row, s in enumerate(sources):
        pts = s.scans[len(s.scans) // 2]
        img = canonical(pts, s.sensor)
        ax = fig.add_subplot(grid[row, :])
        ax.imshow(np.where(img > 0, img, np.nan), cmap="viridis", vmin=0, vmax=40, aspect="auto",
                  interpolation="nearest")
        ax.set_title(f"{s.name} ({s.sensor} -> canonical 64x900): {len(pts):,} points, "
                     f"{np.mean(img > 0):.0%} of pixels filled", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([0, 32, 63])
    for k, group in enumerate(groups):
        ax_fill = fig.add_subplot(grid[-1, 2 * k])
        ax_range = fig.add_subplot(grid[-1, 2 * k + 1])
        for s in group:
            fill = np.mean([(canonical(p, s.sensor) > 0).mean(axis=1) for p in s.scans], axis=0)
            ax_fill.plot(fill, label=s.name)
            r = np.concatenate([np.linalg.norm(p[:, :3], axis=1) for p in s.scans])
            ax_range.hist(r, RANGE_BINS, density=True, histtype="step", label=s.name)
        ax_fill.set_xlabel("canonical row (0 = +3 deg, 63 = -25 deg)", fontsize=8)
        ax_fill.set_ylabel("filled share", fontsize=8)
        ax_fill.legend(fontsize=7)
        ax_range.set_xlabel("range [m]", fontsize=8)
        ax_range.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--png", default=None)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--shared", default="../shared", help="the team's shared folder (data/real/ inside)")
    args = parser.parse_args(argv)
    real = Path(args.shared) / "data" / "real"
    kitti = [Source("real kitti_raw_0005", "HDL-64E", real_scans(real / "kitti_raw_0005", args.frames)),
             Source("sim kitti_like", "HDL-64E", sim_scans("kitti_like", args.seed, args.frames)),
             Source("sim test (benchmark)", "HDL-64E", sim_scans("test", args.seed, args.frames))]
    os0 = [Source("real os0_loop", "OS0-64", real_scans(real / "os0_loop", args.frames)),
           Source("sim os0_like", "OS0-64",
                  sim_scans("os0_like", args.seed, args.frames, OS0_RECORDING_COLUMNS))]
    print(table(kitti + os0))
    if args.png:
        plot([kitti, os0], args.png)
        print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
