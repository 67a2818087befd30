"""Does Over() under the BEV registration's pose lift the service order's Recall@1%?

    python scripts/candidate_pool_study.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt \
        --configs 75/25/2 --weights "" --save runs/s21/vc0.npz --save-only
    python -m scripts.overlap_verify_study --split datasets/val_city --pools runs/s21/vc0.npz \
        --save runs/s21/vc0_verify.npz --out J

The eval counts a database frame as a true match when Over() of Eq. (10) exceeds 0.3, which in this world
holds up to ~40 m away (docs/evaluation.md, "Ground truth"). The queries that Recall@1% misses are revisits
whose best true match stands ~30 m away (sessions 14-15): the fused score ranks such a frame below wrong
places. Over() needs a relative pose, and the BEV registration estimates one for every candidate (yaw, x,
y; ``model.bev.query_to_candidate``). This script computes, for every stored candidate, Over() of the
raised pixels of the candidate's image and the query's reprojected into it under that pose
(``model.verify.verified_overlaps``, delta as ``--delta``), and scores the service order with ``W`` times
that verified overlap added to the fused score (the stored terms with ``verified`` among them,
``scripts.candidate_pool_study.PoolScorer`` with a fourth weight), for each ``W`` of ``--weights`` (0 = the
service order as stored). ``--load`` reads the verified overlaps of an earlier ``--save`` instead of
computing them. ``--nearest T/H`` scores the service's full order instead: the top spot handed to the
nearest agreeing frame (``model.rerank.nearest_agreeing``, T m and H deg; ``scripts/bev_nearest_study.py``),
by both criteria; ``--top1-dir`` keeps each weight's top-1 rows (overlap criterion) for
``scripts/bev_yaw_study.py --top1``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def verified_by_query(seq, unions: dict[int, np.ndarray], shifts: dict, yaws: dict, delta: float,
                      query_columns: np.ndarray | None) -> dict[int, np.ndarray]:
    """Per query, Over() of each candidate under the pose its BEV registration found."""
    from tqdm import tqdm

    from model.bev import BevMatch
    from model.verify import verified_overlaps

    verified = {}
    for query in tqdm(sorted(unions), desc="verified overlap", unit="query"):
        image = np.asarray(seq.ranges[query], dtype=np.float32)
        if query_columns is not None:
            image = np.roll(image, int(query_columns[query]), axis=1)
        union = np.asarray(unions[query], dtype=np.int64)
        match = BevMatch(np.zeros(len(union)), -np.asarray(yaws[query]), np.asarray(shifts[query]))
        candidates = np.asarray(seq.ranges[union], dtype=np.float32)
        verified[query] = verified_overlaps(image, candidates, match, seq.spec, delta)
    return verified


def main() -> None:
    from model.evaluate import EvalConfig, evaluate_scorer, ground_truth, query_shifts
    from model.rerank import BEV_WEIGHT, DESCRIPTOR_WEIGHT, MIN_SEPARATION_M, RING_KEY_WEIGHT
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec
    from scripts.bev_nearest_study import NearestScorer, checked_bev_matches, one_config_pools
    from scripts.candidate_pool_study import TERMS, PoolScorer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--pools", type=Path, required=True, help="an .npz of candidate_pool_study.py --save")
    ap.add_argument("--weights", default="0,0.5,1,2,4", help="W,...: weights of the verified overlap")
    ap.add_argument("--delta", type=float, default=1.0, help="Over()'s range tolerance, m")
    ap.add_argument("--save", type=Path, help="keep the verified overlaps in an .npz")
    ap.add_argument("--load", type=Path, help="read the verified overlaps of an earlier --save")
    ap.add_argument("--save-only", action="store_true", help="score nothing (with --save)")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--exclusion", type=int, default=EvalConfig().exclusion)
    ap.add_argument("--rotate-queries", action="store_true", help="the pools were saved with "
                    "candidate_pool_study.py --rotate-queries: roll each query alike (the eval's random yaw)")
    ap.add_argument("--nearest", help="T/H: score the full service order, the top spot handed to the "
                    "nearest agreeing frame within T m and H deg (the service's 8/20), by both criteria")
    ap.add_argument("--top1-dir", type=Path, help="write each weight's top-1 rows (overlap criterion) here")
    ap.add_argument("--out", type=Path, help="a JSON summary")
    args = ap.parse_args()

    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    arrays, queries = one_config_pools(args.pools)
    unions = {q: arrays[f"union_{q}"] for q in queries}
    if args.load:
        loaded = np.load(args.load)
        verified = {q: loaded[f"verified_{q}"] for q in queries}
        shifts = {q: loaded[f"shift_{q}"] for q in queries}
        yaws = {q: loaded[f"yaw_{q}"] for q in queries}
    else:
        query_columns = query_shifts(seq, EvalConfig(rotate_queries=args.rotate_queries))
        _, shifts, yaws = checked_bev_matches(seq, arrays, queries, query_columns)
        verified = verified_by_query(seq, unions, shifts, yaws, args.delta, query_columns)
        if args.save:
            args.save.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(args.save, delta=args.delta,
                                **{f"verified_{q}": v for q, v in verified.items()},
                                **{f"shift_{q}": shifts[q] for q in queries},
                                **{f"yaw_{q}": yaws[q] for q in queries})
        if args.save_only:
            return
    stored = {q: (arrays[f"descriptor_{q}"], unions[q],
                  {**{t: arrays[f"term_{t}_{q}"] for t in TERMS}, "verified": verified[q]},
                  arrays[f"top_0_{q}"]) for q in queries}
    label = str(arrays["labels"][0])
    rows = []
    for criterion in ("overlap", "distance") if args.nearest else ("overlap",):
        config = EvalConfig(exclusion=args.exclusion, criterion=criterion, rotate_queries=args.rotate_queries)
        gt = ground_truth(seq, config, Path(args.cache), progress=False)
        for weight in (float(w) for w in args.weights.split(",")):
            weights = (RING_KEY_WEIGHT, DESCRIPTOR_WEIGHT, BEV_WEIGHT, weight)
            if args.nearest:
                tolerance, _, heading = args.nearest.partition("/")
                scorer = NearestScorer(label, stored, seq.poses, MIN_SEPARATION_M, weights, shifts,
                                       float(tolerance), yaws, float(heading) if heading else None)
            else:
                scorer = PoolScorer(label, stored, seq.poses, MIN_SEPARATION_M, weights)
            scorer.name = f"verified x {weight:g}"
            result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
            rows.append({"weight": weight, "criterion": criterion, "nearest": args.nearest,
                         "queries": int(sum(r["has_match"] for r in result.top1)),
                         "recall_at_1": result.recall_at_1, "recall_at_1pct": result.recall_at_1pct,
                         "ar_5": result.ar[4], "ar_10": result.ar[9], "f1_max": result.f1_max})
            if args.top1_dir and criterion == "overlap":
                args.top1_dir.mkdir(parents=True, exist_ok=True)
                (args.top1_dir / f"verified_{weight:g}.json").write_text(json.dumps(result.top1))
            print(f"{criterion:>8} verified overlap x {weight:<5g}: R@1 {result.recall_at_1:.4f}  "
                  f"R@1% {result.recall_at_1pct:.4f}  AR@5 {result.ar[4]:.4f}  AR@10 {result.ar[9]:.4f}  "
                  f"F1max {result.f1_max:.4f}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "pools": str(args.pools), "delta": args.delta,
                                        "rotate_queries": args.rotate_queries, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
