"""Does handing the top hit to the frame nearest the BEV-placed query put the hit where the query is?

    python scripts/candidate_pool_study.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt \
        --configs 75/25/2 --weights "" --save runs/s16/s0.npz
    python -m scripts.bev_nearest_study --split datasets/val_city --pools runs/s16/s0.npz --out J

The BEV term (model/bev.py) scores one place alike from every frame within its shift reach (40 m), so the
service's top hit is often a frame of the right street some metres from the query: a true match by the
eval's overlap criterion, not by its 4 m criterion or the demo's 5 m (docs/evaluation.md, "Session 16").
Each registration also says where the query stands (``model.bev.placed_query_xy``). For each tolerance T of
``--tolerances`` (``T/H``: the heading too, within H deg) this script rebuilds the service order that
``candidate_pool_study.py --save`` stored and gives the top spot to ``model.rerank.nearest_agreeing``'s
frame: of the candidates whose registrations place the query within T m of where the top hit's does, the
one standing nearest there (the two swap scores, so the list keeps its distinct places). Every order is
scored by both criteria. It also prints how far from the query's true position the top hit's registration
places it; ``--top1-dir`` keeps each order's top-1 rows for ``scripts/bev_yaw_study.py --top1``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from scripts.candidate_pool_study import PoolScorer

DEFAULT_TOLERANCES = "2,4,8,8/20"


class NearestScorer(PoolScorer):
    """The stored service order with the top spot handed to ``nearest_agreeing``'s frame."""

    def __init__(self, label: str, stored: dict, poses: np.ndarray, separation_m: float,
                 weights: tuple[float, ...], shifts: dict[int, np.ndarray],
                 tolerance_m: float, yaws: dict[int, np.ndarray] | None = None,
                 heading_tolerance_deg: float | None = None) -> None:
        super().__init__(label, stored, poses, separation_m, weights)
        self.shifts, self.tolerance_m = shifts, tolerance_m
        self.yaws, self.heading_tolerance_deg = yaws, heading_tolerance_deg

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        from model.evaluate import nearest_swapped

        scores = super().scores(query, database)
        _, union, _, top = self.stored[query]
        where = np.searchsorted(union, top)
        yaws = None if self.yaws is None else self.yaws[query][where]
        return nearest_swapped(scores, top, self.poses[database[top]], self.shifts[query][where],
                               self.tolerance_m, yaws, self.heading_tolerance_deg)


def bev_matches(seq, pools: dict[int, np.ndarray],
                query_columns: np.ndarray | None = None) -> tuple[dict, dict, dict]:
    """Per query, the service's BEV registration (model.bev defaults) of each stored candidate: scores,
    shifts (m) and relative yaws (deg, ``BevMatch.relative_yaw_deg``). ``query_columns`` rolls each query's
    image by that many columns first (``model.evaluate.query_shifts``: the eval's random yaw)."""
    from tqdm import tqdm

    from model.bev import BevConfig, occupancy, raised_points, register

    config = BevConfig()
    points: dict[int, np.ndarray] = {}
    grids: dict[int, np.ndarray] = {}

    def raised(frame: int) -> np.ndarray:
        if frame not in points:
            points[frame] = raised_points(np.asarray(seq.ranges[frame]), seq.spec, config.raised_m)
        return points[frame]

    def raised_query(frame: int) -> np.ndarray:
        if query_columns is None:
            return raised(frame)
        image = np.roll(np.asarray(seq.ranges[frame]), int(query_columns[frame]), axis=1)
        return raised_points(image, seq.spec, config.raised_m)

    scores, shifts, yaws = {}, {}, {}
    for query in tqdm(sorted(pools), desc="BEV registration", unit="query"):
        union = [int(f) for f in pools[query]]
        for frame in union:
            if frame not in grids:
                grids[frame] = occupancy(raised(frame), config)
        match = register(raised_query(query), np.stack([grids[f] for f in union]), config)
        scores[query], shifts[query], yaws[query] = match.score, match.shift_m, match.relative_yaw_deg
    return scores, shifts, yaws


def one_config_pools(path: Path) -> tuple[Any, list[int]]:
    """The arrays of a ``candidate_pool_study.py --save`` file of one configuration, and its queries."""
    arrays = np.load(path)
    if len(arrays["labels"]) != 1:
        raise SystemExit(f"{path} holds {len(arrays['labels'])} configurations; save one (--configs)")
    return arrays, [int(q) for q in arrays["queries"]]


def stored_pools(arrays, queries: list[int]) -> dict:
    """Per query, the stored candidates in the layout ``PoolScorer`` reads: descriptor scores, the union of
    candidates, each fused term, and the descriptor's top entries."""
    from scripts.candidate_pool_study import TERMS

    return {q: (arrays[f"descriptor_{q}"], arrays[f"union_{q}"],
                {t: arrays[f"term_{t}_{q}"] for t in TERMS}, arrays[f"top_0_{q}"]) for q in queries}


def checked_bev_matches(seq, arrays, queries: list[int], query_columns: np.ndarray | None
                        ) -> tuple[dict, dict, dict]:
    """``bev_matches`` of the stored candidates, printing how far the recomputed scores stray from the
    stored BEV term (0 when the pools were saved with the same model.bev settings)."""
    scores, shifts, yaws = bev_matches(seq, {q: arrays[f"union_{q}"] for q in queries}, query_columns)
    gap = max(float(np.max(np.abs(scores[q] - arrays[f"term_bev_{q}"]), initial=0.0)) for q in queries)
    print(f"largest difference of the recomputed BEV score from the stored term: {gap:.2e}", flush=True)
    return scores, shifts, yaws


def placement_errors(seq, stored: dict, shifts: dict, top1: list[dict]) -> dict:
    """For the correct top-1 hits: how far the hit stands from the query, and how far from the query's true
    position the hit's registration places it (m)."""
    from model.bev import placed_query_xy

    hit_distance, placed_error = [], []
    for row in top1:
        if not row["correct"]:
            continue
        query, match = row["query"], row["match"]
        union = stored[query][1]
        where = int(np.searchsorted(union, match))
        if where >= len(union) or union[where] != match:
            continue  # a hit outside the re-ranked candidates carries no registration
        true_xy = seq.poses[query, :2, 3]
        placed = placed_query_xy(seq.poses[[match]], shifts[query][[where]])[0]
        hit_distance.append(float(np.linalg.norm(seq.poses[match, :2, 3] - true_xy)))
        placed_error.append(float(np.linalg.norm(placed - true_xy)))
    hit_distance, placed_error = np.array(hit_distance), np.array(placed_error)
    return {"correct_hits": len(hit_distance),
            "hit_distance_m_median": float(np.median(hit_distance)),
            "hit_distance_m_p90": float(np.percentile(hit_distance, 90)),
            "placed_error_m_median": float(np.median(placed_error)),
            "placed_error_m_p90": float(np.percentile(placed_error, 90))}


def main() -> None:
    from model.evaluate import EvalConfig, evaluate_scorer, ground_truth, query_shifts
    from model.rerank import BEV_WEIGHT, DESCRIPTOR_WEIGHT, MIN_SEPARATION_M, RING_KEY_WEIGHT
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--pools", type=Path, required=True, help="an .npz of candidate_pool_study.py --save")
    ap.add_argument("--tolerances", default=DEFAULT_TOLERANCES,
                    help="T[/H],...: agreement tolerances, m (and heading, deg)")
    ap.add_argument("--top1-dir", type=Path, help="write each order's top-1 rows (overlap criterion) here, "
                    "for scripts/bev_yaw_study.py --top1")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--exclusion", type=int, default=EvalConfig().exclusion)
    ap.add_argument("--rotate-queries", action="store_true", help="the pools were saved with "
                    "candidate_pool_study.py --rotate-queries: roll each query alike (the eval's random yaw)")
    ap.add_argument("--out", type=Path, help="a JSON summary")
    args = ap.parse_args()

    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    arrays, queries = one_config_pools(args.pools)
    query_columns = query_shifts(seq, EvalConfig(rotate_queries=args.rotate_queries))
    _, shifts, yaws = checked_bev_matches(seq, arrays, queries, query_columns)
    stored = stored_pools(arrays, queries)
    weights = (RING_KEY_WEIGHT, DESCRIPTOR_WEIGHT, BEV_WEIGHT)
    label = str(arrays["labels"][0])
    scorers = [("service order", PoolScorer(label, stored, seq.poses, MIN_SEPARATION_M, weights))]
    for item in args.tolerances.split(","):
        tolerance, _, heading = item.partition("/")
        name = f"nearest agreeing, {float(tolerance):g} m" + (f" / {float(heading):g} deg" if heading else "")
        scorers.append((name, NearestScorer(label, stored, seq.poses, MIN_SEPARATION_M, weights, shifts,
                                            float(tolerance), yaws, float(heading) if heading else None)))
    rows = []
    for criterion in ("overlap", "distance"):
        config = EvalConfig(exclusion=args.exclusion, criterion=criterion, rotate_queries=args.rotate_queries)
        gt = ground_truth(seq, config, Path(args.cache), progress=False)
        for name, scorer in scorers:
            scorer.name = name
            result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
            matched = int(sum(r["has_match"] for r in result.top1))
            row = {"order": name, "criterion": criterion, "queries": matched,
                   "recall_at_1": result.recall_at_1, "recall_at_1pct": result.recall_at_1pct,
                   "recall_at_1pct_sequence": result.recall_at_1pct_sequence,
                   "ar_5": result.ar[4], "ar_10": result.ar[9], "f1_max": result.f1_max}
            if criterion == "overlap":
                row.update(placement_errors(seq, stored, shifts, result.top1))
                if args.top1_dir:
                    args.top1_dir.mkdir(parents=True, exist_ok=True)
                    slug = name.replace(", ", "_").replace(" / ", "_").replace(" ", "")
                    (args.top1_dir / f"{slug}.json").write_text(json.dumps(result.top1))
            rows.append(row)
            placement = (f"  hit distance median {row['hit_distance_m_median']:.1f} m (p90 "
                         f"{row['hit_distance_m_p90']:.1f}), placed error median "
                         f"{row['placed_error_m_median']:.1f} m (p90 {row['placed_error_m_p90']:.1f})"
                         if criterion == "overlap" else "")
            print(f"{criterion:>8} {name:>24}: R@1 {row['recall_at_1']:.4f}  "
                  f"R@1% {row['recall_at_1pct']:.4f}  R@1%seq {row['recall_at_1pct_sequence']:.4f}  "
                  f"AR@5 {row['ar_5']:.4f}  F1max {row['f1_max']:.4f}"
                  f"{placement}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        summary = {"split": args.split, "pools": str(args.pools), "rotate_queries": args.rotate_queries,
                   "rows": rows}
        args.out.write_text(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
