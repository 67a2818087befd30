"""How much of the training ground truth lies beyond a distance cut (the tables' ``pair_max_distance``).

    python -m scripts.label_reach --config configs/v17_narrow_overlap_d80_s0.json --cut 40

Builds (or reads from the cache) the overlap tables of the config's training splits, as training does, and
counts the pairs of frames by the distance between their origins: below ``--cut`` and from the cut to the
config's ``pair_max_distance``. For each band it prints the pairs with Over() > 0.3 (the evaluation's true
match) and the mean Over(). A table cut at ``--cut`` metres labels every pair of the second band as
overlap 0: as a negative for the triplet losses and as a target of 0 for the overlap losses.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.losses import POSITIVE_OVERLAP


def band_counts(overlap: np.ndarray, centres: np.ndarray, lo: float, hi: float) -> tuple[int, int, float]:
    """(pairs, pairs with Over() > POSITIVE_OVERLAP, overlap sum) over the unordered pairs i < j whose
    origins lie in [lo, hi) metres of each other."""
    dist = np.linalg.norm(centres[:, None, :] - centres[None, :, :], axis=-1)
    upper = np.triu(np.ones(dist.shape, dtype=bool), k=1)
    band = upper & (dist >= lo) & (dist < hi)
    values = overlap[band]
    return int(band.sum()), int((values > POSITIVE_OVERLAP).sum()), float(values.sum())


def main() -> None:
    from model.train import TrainConfig, load_split, prepare_sequence, resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", required=True, help="training config whose splits and tables are read")
    ap.add_argument("--cut", type=float, default=40.0, help="the shorter cut to compare with (m)")
    args = ap.parse_args()
    config = TrainConfig.from_file(args.config, {"progress": False})
    if not 0 < args.cut < config.pair_max_distance:
        raise SystemExit(f"--cut must lie in (0, {config.pair_max_distance}), the config's pair_max_distance")
    spec = resolve_spec(config.lidar)
    bands = ((0.0, args.cut), (args.cut, config.pair_max_distance))
    totals = np.zeros((2, 3))
    header = "  ".join(f"{lo:g}-{hi:g} m: pairs, Over>0.3, mean" for lo, hi in bands)
    print(f"{'split/sequence':<24} {header}")
    for root in config.train:
        for seq in load_split(root, spec, Path(config.cache_dir), progress=False):
            ts = prepare_sequence(seq, config, progress=False)
            centres = seq.poses[ts.frames, :3, 3]
            row = [band_counts(ts.overlap, centres, lo, hi) for lo, hi in bands]
            totals += np.array(row)
            cells = "  ".join(f"{n:>8} {p:>7} {s / max(n, 1):.3f}" for n, p, s in row)
            print(f"{seq.name:<24} {cells}")
    (_, near_pos, _), (far_pairs, far_pos, far_sum) = totals
    share = far_pos / max(near_pos + far_pos, 1)
    print(f"all: {int(near_pos)} pairs with Over() > {POSITIVE_OVERLAP} closer than {args.cut:g} m, "
          f"{int(far_pos)} more at {args.cut:g}-{config.pair_max_distance:g} m ({share:.1%} of all such "
          f"pairs); mean Over() {far_sum / max(far_pairs, 1):.3f} over the {int(far_pairs)} pairs of that "
          f"band, which a {args.cut:g} m table labels 0")


if __name__ == "__main__":
    main()
