"""Compare simulated scans with a real KITTI scan: point count, fill, ring structure, range and intensity.

    python -m sim.compare ../shared/data/kitti-real/000015.bin [--preset test] [--every 100] [--png out.png]

Prints the real scan's statistics and the mean [min, max] over every ``--every``-th frame of the preset's
first sequence, and writes the comparison PNG (range images, histograms, per-row fill) for frame 300.
"""

from __future__ import annotations

import argparse

import numpy as np

# Rows filled below this share count as empty rows (ring structure).
EMPTY_ROW_SHARE: float = 0.05
PNG_FRAME: int = 300


def scan_stats(points: np.ndarray, spec) -> dict[str, float]:
    from model.range_image import project

    r = np.linalg.norm(points[:, :3], axis=1)
    img = project(points, spec).range
    return {"points": float(len(points)), "fill": float((img > 0).mean()),
            "empty_rows": float(((img > 0).mean(axis=1) < EMPTY_ROW_SHARE).sum()),
            "range_median": float(np.median(r)), "range_p95": float(np.percentile(r, 95)),
            "intensity_mean": float(points[:, 3].mean()), "intensity_median": float(np.median(points[:, 3])),
            "intensity_p95": float(np.percentile(points[:, 3], 95)),
            "intensity_zero": float((points[:, 3] == 0).mean())}


def main(argv: list[str] | None = None) -> None:
    from model.formats import read_kitti_bin
    from model.range_image import get_preset
    from sim.plan import plan_sequence, scan_frame
    from sim.plots import plot_real_vs_sim
    from sim.presets import get_sim_preset
    from sim.sensor import Lidar

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("real")
    parser.add_argument("--preset", default="test")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--png", default=None)
    args = parser.parse_args(argv)
    spec = get_preset("HDL-64E")
    real = read_kitti_bin(args.real)
    cfg = get_sim_preset(args.preset)[0]
    plan = plan_sequence(cfg, args.seed)
    lidar = Lidar(cfg.sensor)
    sims = [scan_stats(scan_frame(plan, lidar, i)[0], spec) for i in range(0, len(plan.traj), args.every)]
    real_stats = scan_stats(real, spec)
    print(f"{'':18s} {'real':>10s}   sim mean [min, max] over {len(sims)} frames")
    for key, value in real_stats.items():
        col = np.array([s[key] for s in sims])
        print(f"{key:18s} {value:10.3f}   {col.mean():.3f} [{col.min():.3f}, {col.max():.3f}]")
    if args.png:
        frame = min(PNG_FRAME, len(plan.traj) - 1)
        plot_real_vs_sim(real, scan_frame(plan, lidar, frame)[0], spec, args.png)
        print(f"wrote {args.png} (frame {frame})")


if __name__ == "__main__":
    main()
