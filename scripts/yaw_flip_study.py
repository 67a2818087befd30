"""Where the service's relative yaw goes wrong: half-turn flips on reverse revisits.

    python scripts/yaw_flip_study.py --split datasets/val_city_s1 --checkpoint runs/v6_shipped/cctnet.pt

Runs the service's order (descriptor, then the 50 best candidates re-ranked by range-image alignment
fused with the ring-key distance, over the query's lateral views: ``--lateral-offsets``, the service's
default unless told; ``--lateral-offsets 0`` is session 9's order; without the service's ring-key
candidates and descriptor term) on one split, keeps the correct top-1 matches, and splits their yaw
errors into bands. For the reverse revisits (true relative yaw within ``REVERSE_DEG`` of a half turn) it
also prints the alignment's own correlation of the two range images as taken near a zero shift and near a
half-turn shift, each the best within ``WINDOW_DEG``, for the flipped pairs and for those that come out
right: which of the two peaks the range images favour.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CANDIDATES = 50
REVERSE_DEG = 30.0  # |true yaw| > 180 - this counts as a reverse revisit
FLIP_DEG = 170.0  # an error above this is a half-turn flip
WINDOW_DEG = 5.0
NEAR_DEG = 20.0  # the other matches: how many come out within this
ERROR_BANDS = ((0.0, 5.0), (5.0, 20.0), (20.0, 90.0), (90.0, FLIP_DEG), (FLIP_DEG, 180.1))


def correlation_curve(query: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """The alignment's own correlation (``model.yaw.circular_correlation`` of the pooled range images that
    ``model.rerank.align`` compares) at every column shift, not only at its peak."""
    from model.rerank import COLUMN_POOL, ROW_POOL, alignment_input
    from model.yaw import circular_correlation

    return circular_correlation(alignment_input(query, ROW_POOL, COLUMN_POOL),
                                alignment_input(candidate, ROW_POOL, COLUMN_POOL))


def best_near(curve: np.ndarray, centre: int, half_width: int) -> float:
    return float(curve[(centre + np.arange(-half_width, half_width + 1)) % len(curve)].max())


def main() -> None:
    from model import metrics
    from model.evaluate import EvalConfig, build_scorers, evaluate_scorer, ground_truth
    from model.rerank import COLUMN_POOL, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M, parse_lateral_offsets
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True, help="dataset root")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--lateral-offsets", default=",".join(f"{o:g}" for o in LATERAL_OFFSETS_M),
                    help="comma list of metres (model.rerank.align_lateral) [the service's default]")
    args = ap.parse_args()
    offsets = parse_lateral_offsets(args.lateral_offsets)

    config = EvalConfig()
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    # The scorers of `cctnet eval --rerank CANDIDATES --ring-key --lateral-offsets ...`; the last one is the
    # service's order.
    scorer = build_scorers(seq, config, [("model", args.checkpoint)], [], progress=False, rerank=CANDIDATES,
                           ring_key=True, lateral_offsets_m=offsets,
                           lateral_penalty=LATERAL_PENALTY_PER_M if offsets != (0.0,) else 0.0)[-1]
    result = evaluate_scorer(scorer, seq, ground_truth(seq, config, Path(args.cache), progress=False), config,
                             with_yaw=False)
    good = np.array([(r["query"], r["match"]) for r in result.top1 if r["correct"]], dtype=np.int64)
    estimated = scorer.yaw_many(good)
    true = metrics.relative_yaw_deg(seq.poses[good[:, 0]], seq.poses[good[:, 1]])
    error = metrics.yaw_errors(estimated, true)
    print(f"{args.split}: Recall@1 {result.recall_at_1:.3f}, {len(good)} correct top-1 matches, yaw error "
          f"median {np.median(error):.2f} deg, mean {error.mean():.2f} deg")
    for lo, hi in ERROR_BANDS:
        band = (error >= lo) & (error < hi)
        print(f"  error {lo:5.1f}-{min(hi, 180.0):5.1f} deg: {int(band.sum()):4d} matches")
    reverse = np.abs(true) > 180.0 - REVERSE_DEG
    flipped = reverse & (error > FLIP_DEG)
    print(f"  reverse revisits: {int(reverse.sum())}, of which flipped by a half turn: {int(flipped.sum())}")
    print(f"  other matches: {int((~reverse).sum())}, of which within {NEAR_DEG:g} deg: "
          f"{int((~reverse & (error < NEAR_DEG)).sum())}")
    half_width = max(1, round(WINDOW_DEG / (seq.spec.column_deg * COLUMN_POOL)))
    for label, mask in (("flipped", flipped), ("reverse, right", reverse & ~flipped)):
        peaks = []
        for q, c in good[mask]:
            curve = correlation_curve(np.asarray(seq.ranges[q], np.float32),
                                         np.asarray(seq.ranges[c], np.float32))
            peaks.append((best_near(curve, 0, half_width), best_near(curve, len(curve) // 2, half_width)))
        if peaks:
            near_zero, near_half = np.array(peaks).T
            print(f"  {label:15s} correlation near 0 deg {near_zero.mean():.3f}, near 180 deg "
                  f"{near_half.mean():.3f} (means over {len(peaks)})")


if __name__ == "__main__":
    main()
