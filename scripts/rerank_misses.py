"""Where the second stage still misses: how far the wrong top-1 is, and what kind of revisit was missed.

    python scripts/rerank_misses.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt

Runs the service's order (``cctnet eval --rerank 50 --ring-key`` with the default lateral views,
``--ring-key-candidates 25`` and ``--descriptor-weight 0.3``) on one split; ``--descriptor-weight 0`` gives
session 11's study, and ``--ring-key-candidates 0`` as well session 10's.
For each query with a true match whose top-1 is wrong it counts: the distance from the query to its wrong
top-1; for the nearest earlier frame outside the exclusion window, its distance and the heading difference
(same way, crossing, reverse); whether a true match was among the re-ranked candidates at all (if not,
re-ranking could not find it); and where the nearest true match lies in the query's own frame (ahead or
behind along its x axis, to the side along y), which says what a moved viewpoint would have to cover.

``--moved-views`` then tries the move that the crossings would need (session 11). In a crossing miss the
query drives away from or towards a junction that an earlier pass crossed, and its nearest true match is
the earlier frame at the junction, 10-40 m ahead or behind: a sideways view (``model.rerank.lateral_views``)
cannot cover that. For every crossing miss the query's points are reprojected as a sensor moved ``dx``
metres along its own x axis would see them (the lateral views' reprojection and hole filling), and the
best alignment peak (``model.rerank.align``) of the nearest true match over those views, less a penalty
per metre, is compared with the wrong top-1's over the same views. A move that helps makes the true match
win.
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
MOVES_M = (0.0, -10.0, 10.0, -15.0, 15.0, -20.0, 20.0, -25.0, 25.0)
MOVE_PENALTIES = (0.0, 0.002, 0.005, 0.01)


def heading_deg(poses: np.ndarray) -> np.ndarray:
    """Yaw of each pose's x axis in the world frame, degrees."""
    return np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))


def in_query_frame(pose: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """World point ``xy`` in the frame of the 4x4 ``pose``: (ahead along its x axis, left along its y)."""
    return pose[:2, :2].T @ (np.asarray(xy, dtype=np.float64) - pose[:2, 3])


def moved_views(image: np.ndarray, spec, moves_m: tuple[float, ...]) -> np.ndarray:
    """Range image ``[H, W]`` as seen from the sensor moved ``dx`` metres along its x axis, per move."""
    from model.range_image import range_image, unproject
    from model.rerank import fill_holes

    image = np.asarray(image, dtype=np.float32)
    points, _ = unproject(image, spec)
    return np.stack([image if dx == 0 else fill_holes(range_image(points - np.array([dx, 0.0, 0.0]), spec))
                     for dx in moves_m])


def report_moved_views(true_peaks: np.ndarray, wrong_peaks: np.ndarray) -> None:
    """Print how often the true match out-aligns the wrong top-1 over ``MOVES_M``, per penalty."""
    print(f"  crossings, views moved along x by {MOVES_M} m: alignment peak as taken, true match median "
          f"{np.median(true_peaks[:, 0]):.3f} against the wrong top-1's {np.median(wrong_peaks[:, 0]):.3f}; "
          f"the true match's best over the moves, median {np.median(true_peaks.max(axis=1)):.3f}")
    cost = np.abs(np.array(MOVES_M))
    for penalty in MOVE_PENALTIES:
        true_best = (true_peaks - penalty * cost).max(axis=1)
        wrong_best = (wrong_peaks - penalty * cost).max(axis=1)
        wins = int((true_best > wrong_best).sum())
        print(f"    penalty {penalty:g} per m: the true match wins for {wins} of {len(true_peaks)}")


def main() -> None:
    from model.evaluate import EvalConfig, build_scorers, evaluate_scorer, first_correct, ground_truth
    from model.rerank import DESCRIPTOR_WEIGHT, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M, align
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True, help="dataset root")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--ring-key-candidates", type=int, default=RING_KEY_CANDIDATES)
    ap.add_argument("--descriptor-weight", type=float, default=DESCRIPTOR_WEIGHT)
    ap.add_argument("--moved-views", action="store_true", help="also align the crossing misses' queries as "
                    "seen from sensors moved ahead or back (MOVES_M)")
    args = ap.parse_args()

    config = EvalConfig()
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    scorer = build_scorers(seq, config, [("model", args.checkpoint)], [], progress=False, rerank=CANDIDATES,
                           ring_key=True, lateral_offsets_m=LATERAL_OFFSETS_M,
                           lateral_penalty=LATERAL_PENALTY_PER_M,
                           ring_key_candidates=args.ring_key_candidates,
                           descriptor_weight=args.descriptor_weight)[-1]
    result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
    xy, heading = seq.poses[:, :2, 3], heading_deg(seq.poses)
    top1_m, nearest_m, turn_deg, in_candidates, match_xy, true_peaks, wrong_peaks = [], [], [], [], [], [], []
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
        if args.moved_views and SAME_WAY_DEG <= turn_deg[-1] < REVERSE_DEG:
            pair = np.asarray(seq.ranges[[true_match, row["match"]]])
            views = moved_views(seq.ranges[query], seq.spec, MOVES_M)
            peaks = np.stack([align(view, pair)[1] for view in views])
            true_peaks.append(peaks[:, 0])
            wrong_peaks.append(peaks[:, 1])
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
    if true_peaks:
        report_moved_views(np.array(true_peaks), np.array(wrong_peaks))


if __name__ == "__main__":
    main()
