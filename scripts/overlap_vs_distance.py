"""Over() of Eq. (10) against the distance between scans, with and without the ground pixels.

    python scripts/overlap_vs_distance.py --split datasets/val --ground-below -1.4

Samples pairs more than 100 frames apart in distance bands and prints the mean overlap and the share above
0.3 (the evaluation's true-match threshold), once on the images as they are and once with every pixel
lower than ``--ground-below`` metres in the sensor frame removed (a sensor 1.73 m above flat ground sees
the ground at about -1.73 m).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

BANDS = ((0, 3), (3, 6), (6, 10), (10, 20), (20, 30), (30, 40), (40, 60))
MIN_FRAME_GAP = 100


def without_ground(ranges: np.ndarray, elevations_deg: np.ndarray, below_z: float) -> np.ndarray:
    """Range images with the pixels whose centre lies lower than ``below_z`` marked empty (-1)."""
    sin_pitch = np.sin(np.radians(elevations_deg)).astype(np.float32)[:, None]
    low = (ranges > 0) & (ranges * sin_pitch < below_z)
    return np.where(low, np.float32(-1.0), ranges)


def main() -> None:
    from model.overlap import OverlapComputer
    from model.train import load_split, resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="datasets/val")
    ap.add_argument("--lidar", default="HDL-64E")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--ground-below", type=float, default=-1.4)
    ap.add_argument("--pairs-per-band", type=int, default=60)
    args = ap.parse_args()
    spec = resolve_spec(args.lidar)
    seq = load_split(args.split, spec, Path(args.cache), False)[0]
    ranges = np.asarray(seq.ranges, dtype=np.float32)
    xyz = seq.poses[:, :3, 3]
    for label, images in (("all pixels", ranges),
                          (f"without pixels below z = {args.ground_below} m",
                           without_ground(ranges, spec.beam_elevations_deg(), args.ground_below))):
        rng = np.random.default_rng(0)
        kept = (images > 0).sum() / max((ranges > 0).sum(), 1)
        print(f"{label} (share of valid pixels kept: {kept:.3f})")
        computer = OverlapComputer(spec)
        for lo, hi in BANDS:
            pairs: list[tuple[int, int]] = []
            for _ in range(200_000):
                if len(pairs) == args.pairs_per_band:
                    break
                i, j = rng.integers(len(xyz), size=2)
                if lo <= np.linalg.norm(xyz[i] - xyz[j]) < hi and abs(int(i) - int(j)) > MIN_FRAME_GAP:
                    pairs.append((int(i), int(j)))
            if not pairs:
                print(f"  {lo:>2}-{hi:<2} m: no pairs")
                continue
            values = computer.pairs(images, seq.poses, np.array(pairs), progress=False)
            print(f"  {lo:>2}-{hi:<2} m: mean {values.mean():.2f}, share > 0.3 {(values > 0.3).mean():.2f}"
                  f" ({len(pairs)} pairs)")


if __name__ == "__main__":
    main()
