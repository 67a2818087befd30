"""Does a bird's-eye-view registration score (model/bev.py) fix the service order's misses?

    python scripts/bev_rerank_study.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt

Runs the service's order (``RerankScorer`` with the service's defaults: 50 + 25 by ring key, lateral views,
ring-key fusion, descriptor term 0.3; ``--candidates`` and ``--ring-key-candidates`` change the counts)
and, for every query, the BEV score of each re-ranked candidate. Each weight ``w`` of ``--bev-weights``
then scores the order ``fused + w * bev`` with the eval's own protocol (``model.evaluate.evaluate_scorer``),
one line per weight; ``w = 0`` is the order without the term. With ``--save`` the per-query arrays go to
an .npz so that other weights can be tried without recomputing.

``--breakdown FILE.npz --breakdown-weight W`` reads such a file instead and says which queries the term at
weight W breaks and which it fixes against ``w = 0``: how far the top-1 of each order stands from the query,
its BEV score and its Over() with the query (session 12's look at val_city seed 2).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


class PrecomputedScorer:
    """Scores from stored per-query candidate scores, in ``RerankScorer``'s form."""

    def __init__(self, name: str, base: dict, ordered: dict) -> None:
        self.name, self.base, self.ordered = name, base, ordered

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        top, fused = self.ordered[query]
        scores = self.base[query].copy()
        scores[top] = fused
        return scores


def breakdown(seq, gt, arrays, weight: float, exclusion: int) -> None:
    """Print what the BEV term at ``weight`` changes against ``w = 0`` (see the module docstring)."""
    broken, fixed = [], []
    for query in arrays["queries"]:
        database = np.arange(0, int(query) - exclusion)
        if not gt.has_match(int(query), database):
            continue
        top, fused, bev = arrays[f"top_{query}"], arrays[f"fused_{query}"], arrays[f"bev_{query}"]
        frames = database[top]
        before, after = int(np.argmax(fused)), int(np.argmax(fused + weight * bev))
        match = gt.is_match(int(query), frames[[before, after]])
        if match[0] == match[1]:
            continue
        here = seq.poses[int(query)][:2, 3]
        row = [np.linalg.norm(seq.poses[frames[k]][:2, 3] - here) for k in (before, after)]
        row += [bev[before], bev[after], *gt.overlaps(int(query), frames[[before, after]])]
        (broken if match[0] else fixed).append(row)
    for label, rows in (("broken", broken), ("fixed", fixed)):
        print(f"{label} by the term at weight {weight:g}: {len(rows)} queries")
        if rows:
            a = np.array(rows)
            medians = np.median(a, axis=0)
            print(f"  top-1 without / with the term, medians: distance {medians[0]:.1f} / {medians[1]:.1f} m,"
                  f" BEV score {medians[2]:.3f} / {medians[3]:.3f}, Over() {medians[4]:.3f} / "
                  f"{medians[5]:.3f} (range with the term {a[:, 5].min():.3f}-{a[:, 5].max():.3f})")


def main() -> None:
    from tqdm import tqdm

    from model.bev import BevConfig, occupancy, raised_points, register
    from model.evaluate import EvalConfig, RerankScorer, build_scorers, evaluate_scorer, ground_truth
    from model.rerank import DESCRIPTOR_WEIGHT, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--bev-weights", default="0,0.25,0.5,1,2,4")
    ap.add_argument("--yaw-steps", type=int, default=36)
    ap.add_argument("--cell", type=float, default=1.0)
    ap.add_argument("--max-shift", type=float, default=30.0)
    ap.add_argument("--candidates", type=int, default=50, help="descriptor candidates [50, the service's]")
    ap.add_argument("--ring-key-candidates", type=int, default=25, help="ring-key candidates [25]")
    ap.add_argument("--save", type=Path)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--breakdown", type=Path, help="an .npz of --save: report on it instead of running")
    ap.add_argument("--breakdown-weight", type=float, default=100.0)
    args = ap.parse_args()

    config = EvalConfig()
    bev_config = BevConfig(cell_m=args.cell, max_shift_m=args.max_shift, yaw_steps=args.yaw_steps)
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    if args.breakdown:
        breakdown(seq, gt, np.load(args.breakdown), args.breakdown_weight, config.exclusion)
        return
    base = build_scorers(seq, config, [("model", args.checkpoint)], [], progress=False)[0]
    service = RerankScorer(base, args.candidates, ring_key=True, lateral_offsets_m=LATERAL_OFFSETS_M,
                           lateral_penalty=LATERAL_PENALTY_PER_M,
                           ring_key_candidates=args.ring_key_candidates, descriptor_weight=DESCRIPTOR_WEIGHT)
    points = [raised_points(np.asarray(seq.ranges[i], dtype=np.float32), seq.spec, bev_config.raised_m)
              for i in tqdm(range(len(seq)), desc="raised points", unit="scan")]
    grids = np.stack([occupancy(p, bev_config) for p in points])
    stored_base, stored_top, stored_fused, stored_bev, stored_match = {}, {}, {}, {}, {}
    for query in tqdm(range(config.exclusion + 1, len(seq)), desc="bev", unit="query"):
        database = np.arange(0, query - config.exclusion)
        descriptor = np.asarray(base.scores(query, database), dtype=np.float64)
        top = service.candidate_positions(query, database, descriptor)
        scores = service.scores(query, database)
        match = register(points[query], grids[database[top]], bev_config)
        stored_base[query], stored_top[query] = scores, top
        stored_fused[query], stored_bev[query] = scores[top], match.score
        stored_match[query] = gt.is_match(query, database[top]) if gt.has_match(query, database) else None
    rows = []
    for weight in [float(w) for w in args.bev_weights.split(",")]:
        ordered = {q: (stored_top[q], stored_fused[q] + weight * stored_bev[q]) for q in stored_top}
        result = evaluate_scorer(PrecomputedScorer(f"bev {weight:g}", stored_base, ordered), seq, gt, config,
                                 with_yaw=False)
        rows.append({"bev_weight": weight, "recall_at_1": result.recall_at_1,
                     "recall_at_1pct": result.recall_at_1pct, "f1_max": result.f1_max})
        print(f"bev weight {weight:5g}: R@1 {result.recall_at_1:.4f}  R@1% {result.recall_at_1pct:.4f}  "
              f"F1max {result.f1_max:.4f}", flush=True)
    if args.save:
        queries = sorted(stored_top)
        np.savez_compressed(args.save, queries=np.array(queries),
                            **{f"top_{q}": stored_top[q] for q in queries},
                            **{f"fused_{q}": stored_fused[q] for q in queries},
                            **{f"bev_{q}": stored_bev[q] for q in queries})
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        summary = {"split": args.split, "bev": vars(bev_config), "candidates": args.candidates,
                   "ring_key_candidates": args.ring_key_candidates, "rows": rows}
        args.out.write_text(json.dumps(summary, indent=1, default=str))


if __name__ == "__main__":
    main()
