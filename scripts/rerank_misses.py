"""Where the second stage still misses: how far the wrong top-1 is, and what kind of revisit was missed.

    python scripts/rerank_misses.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt

Runs the service's order (``cctnet eval --rerank 50 --ring-key`` with the default lateral views and
``--ring-key-candidates 25``; ``--ring-key-candidates 0`` gives session 10's first study) on one split.
For each query with a true match whose top-1 is wrong it counts: the distance from the query to its wrong
top-1; for the nearest earlier frame outside the exclusion window, its distance and the heading difference
(same way, crossing, reverse); whether a true match was among the re-ranked candidates at all (if not,
re-ranking could not find it); and where the nearest true match lies in the query's own frame (ahead or
behind along its x axis, to the side along y), which says what a moved viewpoint would have to cover.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CANDIDATES = 50
RING_KEY_CANDIDATES = 25
NEAR_MISS_M = 20.0
SAME_WAY_DEG = 30.0
REVERSE_DEG = 150.0


def heading_deg(poses: np.ndarray) -> np.ndarray:
    """Yaw of each pose's x axis in the world frame, degrees."""
    return np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))


def in_query_frame(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """World point ``xy`` in the frame of the 4x4 ``pose``: (ahead along its x axis, left along its y)."""
    return pose[:2, :2].T @ (np.asarray(xy, dtype=np.float64) - pose[:2, 3])


def main() -> None:
    from model.evaluate import EvalConfig, build_scorers, evaluate_scorer, first_correct, ground_truth
    from model.rerank import LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True, help="dataset root")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--ring-key-candidates", type=int, default=RING_KEY_CANDIDATES)
    args = ap.parse_args()

    config = EvalConfig()
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    scorer = build_scorers(seq, config, [("model", args.checkpoint)], [], progress=False, rerank=CANDIDATES,
                           ring_key=True, lateral_offsets_m=LATERAL_OFFSETS_M,
                           lateral_penalty=LATERAL_PENALTY_PER_M,
                           ring_key_candidates=args.ring_key_candidates)[-1]
    result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
    xy, heading = seq.poses[:, :2, 3], heading_deg(seq.poses)
    top1_m, nearest_m, turn_deg, in_candidates, match_xy = [], [], [], [], []
    for row in result.top1:
        if not row["has_match"] or row["correct"]:
            continue
        query = row["query"]
        database = np.arange(0, query - config.exclusion)
        distance = np.linalg.norm(xy[database] - xy[query], axis=1)
        nearest = database[np.argmin(distance)]
        top1_m.append(float(np.linalg.norm(xy[row["match"]] - xy[query])))
        nearest_m.append(float(distance.min()))
        turn_deg.append(abs((heading[query] - heading[nearest] + 180.0) % 360.0 - 180.0))
        reranked = scorer.candidate_positions(query, database, scorer.base.scores(query, database))
        in_candidates.append(first_correct(gt, query, database[reranked]) >= 0)
        by_distance = database[np.argsort(distance, kind="stable")]
        true_match = by_distance[first_correct(gt, query, by_distance)]
        match_xy.append(in_query_frame(seq.poses[query], xy[true_match]))
    top1_m, nearest_m, turn_deg, in_candidates, match_xy = map(
        np.array, (top1_m, nearest_m, turn_deg, in_candidates, match_xy))
    print(f"{args.split}: {scorer.name} Recall@1 {result.recall_at_1:.4f}, {len(top1_m)} misses of "
          f"{result.queries_with_match} queries with a match")
    if not len(top1_m):
        return
    print(f"  wrong top-1 from the query: median {np.median(top1_m):.1f} m, within {NEAR_MISS_M:g} m: "
          f"{int((top1_m < NEAR_MISS_M).sum())}")
    kinds = (("same way", turn_deg < SAME_WAY_DEG),
             ("crossing", (turn_deg >= SAME_WAY_DEG) & (turn_deg < REVERSE_DEG)),
             ("reverse", turn_deg >= REVERSE_DEG))
    for label, mask in kinds:
        nearest = f"{np.median(nearest_m[mask]):.1f} m" if mask.any() else "-"
        print(f"  {label:9s}: {int(mask.sum()):4d} misses, nearest earlier frame median {nearest}, a true "
              f"match among the re-ranked candidates for {int(in_candidates[mask].sum())}")
        if mask.any():
            ahead, side = np.abs(match_xy[mask, 0]), np.abs(match_xy[mask, 1])
            print(f"             nearest true match in the query's frame: |x| median "
                  f"{np.median(ahead):.1f} m, |y| median {np.median(side):.1f} m")


if __name__ == "__main__":
    main()
