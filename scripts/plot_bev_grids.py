"""Plot the bird's-eye-view occupancy grids (model/bev.py) of some frames of a split side by side.

    python scripts/plot_bev_grids.py --split datasets/val_city_s2 --frames 697,49,342 \
        --labels "query 697,true match 49 (3.6 m),BEV's pick 342 (75 m)" --out bev_grids.png

Each panel is one frame's raised points (``model.bev.raised_points``) on the grid of ``--cell`` metres, in
the sensor's frame (x up, y left).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from model.bev import BevConfig, occupancy, raised_points
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--frames", required=True, help="comma list of frame indices")
    ap.add_argument("--labels", default=None, help="comma list of panel titles [the frame indices]")
    ap.add_argument("--cell", type=float, default=1.0, help="grid cell, metres [1; the service uses 2]")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    frames = [int(f) for f in args.frames.split(",")]
    labels = args.labels.split(",") if args.labels else [f"frame {f}" for f in frames]
    if len(labels) != len(frames):
        raise SystemExit("--labels needs one title per frame")
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    config = BevConfig(cell_m=args.cell)
    fig, axes = plt.subplots(1, len(frames), figsize=(4.5 * len(frames), 4.8))
    for ax, frame, label in zip(np.atleast_1d(axes), frames, labels, strict=True):
        grid = occupancy(raised_points(np.asarray(seq.ranges[frame], dtype=np.float32), seq.spec), config)
        # rows are x (drawn upwards), columns y; flipped so that +y (left of the sensor) is drawn on the left
        extent = (config.radius_m, -config.radius_m, -config.radius_m, config.radius_m)
        ax.imshow(grid[:, ::-1], origin="lower", cmap="gray_r", extent=extent)
        ax.set_title(label)
        ax.set_xlabel("y (m, left)")
        ax.set_ylabel("x (m, ahead)")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
