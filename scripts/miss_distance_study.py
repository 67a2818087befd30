"""What the service order finds, by how far each query's nearest true match stands.

    python scripts/candidate_pool_study.py --split datasets/test --checkpoint runs/v6_shipped/cctnet.pt \
        --configs 75/25/2 --weights "" --save runs/s32/test.npz --save-only
    python -m scripts.miss_distance_study --split datasets/test --pools runs/s32/test.npz --out J

Rebuilds the service's default order from the stored pools, as ``scripts.bev_nearest_study`` does (the
nearest agreeing frame first, 8 m / 20 deg), ranks every counted query's whole database by it, and finds the
rank of the first true match (overlap criterion). The distance to the query's nearest true match comes from
walking its database nearest first. Prints Recall@1 and Recall@N (N = the R@1%seq count, 1% of the
sequence) in bands of that distance, so one sees whether the misses are places the robot has been or
frames far away that only just overlap (docs/evaluation.md, "Session 32").
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from scripts.bev_nearest_study import NearestScorer, checked_bev_matches, one_config_pools, stored_pools

DEFAULT_BANDS = "0,4,10,30,60"


def band_table(nearest_true_m: np.ndarray, first_rank: np.ndarray, edges: list[float], n: int,
               nearest_frame_m: np.ndarray | None = None) -> list[dict]:
    """Per band ``[edges[k], edges[k+1])`` of the nearest true match's distance (the last band is open):
    how many queries, and the share whose first true match is at rank 0 (R@1) and below rank ``n`` (R@n,
    "recall_at_n"). ``first_rank`` is -1 where no true match was ranked. With ``nearest_frame_m`` (each
    query's nearest database frame of any kind), each band also holds its range ("nearest_frame_m")."""
    found = first_rank >= 0
    rows = []
    for k, lo in enumerate(edges):
        hi = edges[k + 1] if k + 1 < len(edges) else np.inf
        inside = (nearest_true_m >= lo) & (nearest_true_m < hi)
        count = int(inside.sum())
        row = {"from_m": float(lo), "to_m": float(hi), "queries": count,
               "recall_at_1": float((first_rank[inside] == 0).mean()) if count else float("nan"),
               "recall_at_n": float((found & (first_rank < n))[inside].mean()) if count else float("nan")}
        if nearest_frame_m is not None and count:
            frames = nearest_frame_m[inside]
            row["nearest_frame_m"] = [float(frames.min()), float(frames.max())]
        rows.append(row)
    return rows


def first_ranks(seq, gt, scorer, exclusion: int) -> dict[str, np.ndarray]:
    """For each query with a true match ("query"): the rank of its first true match in ``scorer``'s order of
    the whole database ("first_rank", -1: none), the distance to its nearest true match and to its nearest
    earlier frame of any kind ("nearest_true_m", "nearest_frame_m"), and whether a true match is among the
    candidates the service re-ranked ("true_in_candidates")."""
    from tqdm import tqdm

    from model.evaluate import first_correct

    xy = seq.poses[:, :2, 3]
    out: dict[str, list] = {"query": [], "first_rank": [], "nearest_true_m": [], "nearest_frame_m": [],
                            "true_in_candidates": []}
    for i in tqdm(range(exclusion + 1, len(seq)), desc="ranks", unit="query"):
        database = np.arange(0, i - exclusion)
        if not gt.has_match(i, database):
            continue
        ranked = database[np.argsort(-scorer.scores(i, database), kind="stable")]
        distance = np.linalg.norm(xy[database] - xy[i], axis=1)
        order = np.argsort(distance, kind="stable")
        nearest_match = first_correct(gt, i, database[order])
        if nearest_match < 0:
            raise RuntimeError(f"query {i} counts but no database frame is a true match")
        candidates = np.asarray(scorer.stored[i][1]) if i in scorer.stored else np.zeros(0, dtype=np.int64)
        out["query"].append(i)
        out["first_rank"].append(first_correct(gt, i, ranked))
        out["nearest_true_m"].append(float(distance[order[nearest_match]]))
        out["nearest_frame_m"].append(float(distance[order[0]]))
        out["true_in_candidates"].append(bool(len(candidates)) and bool(gt.is_match(i, candidates).any()))
    return {key: np.array(value) for key, value in out.items()}


def main() -> None:
    from model import metrics
    from model.evaluate import EvalConfig, ground_truth
    from model.rerank import (
        BEV_WEIGHT,
        DESCRIPTOR_WEIGHT,
        MIN_SEPARATION_M,
        NEAREST_HEADING_TOLERANCE_DEG,
        NEAREST_TOLERANCE_M,
        RING_KEY_WEIGHT,
    )
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--pools", type=Path, required=True, help="an .npz of candidate_pool_study.py --save")
    ap.add_argument("--bands", default=DEFAULT_BANDS, help="band edges of the nearest true match, m")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--out", type=Path, help="a JSON file: the bands and every query's rank and distance")
    args = ap.parse_args()

    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    arrays, pool_queries = one_config_pools(args.pools)
    _, shifts, yaws = checked_bev_matches(seq, arrays, pool_queries, None)
    scorer = NearestScorer(str(arrays["labels"][0]), stored_pools(arrays, pool_queries), seq.poses,
                           MIN_SEPARATION_M, (RING_KEY_WEIGHT, DESCRIPTOR_WEIGHT, BEV_WEIGHT), shifts,
                           NEAREST_TOLERANCE_M, yaws, NEAREST_HEADING_TOLERANCE_DEG)
    config = EvalConfig()
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    found = first_ranks(seq, gt, scorer, config.exclusion)
    gt.save()
    n = int(metrics.top_percent_count(len(seq)))
    ranks, nearest = found["first_rank"], found["nearest_true_m"]
    rows = band_table(nearest, ranks, [float(v) for v in args.bands.split(",")], n, found["nearest_frame_m"])
    hit = (ranks >= 0) & (ranks < n)
    print(f"{len(ranks)} queries with a true match: R@1 {(ranks == 0).mean():.4f}, R@{n} {hit.mean():.4f}")
    for row in rows:
        reach = (f", nearest earlier frame {row['nearest_frame_m'][0]:.1f}-{row['nearest_frame_m'][1]:.1f} m"
                 if "nearest_frame_m" in row else "")
        print(f"nearest true match {row['from_m']:4g}-{row['to_m']:<4g} m: {row['queries']:5d} queries, "
              f"R@1 {row['recall_at_1']:.3f}, R@{n} {row['recall_at_n']:.3f}{reach}")
    missed = ~hit
    in_candidates = int(found["true_in_candidates"][missed].sum())
    print(f"missed at R@{n}: {int(missed.sum())}, {in_candidates} of them with a true match among the "
          f"re-ranked candidates; the ranks of their first true match: {np.sort(ranks[missed]).tolist()}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "pools": str(args.pools), "n": n, "bands": rows,
                                        **{key: value.tolist() for key, value in found.items()}}, indent=1))


if __name__ == "__main__":
    main()
