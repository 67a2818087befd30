"""Does listing distinct places first (model.rerank.distinct_places) lift Recall@1% of the service order?

    python scripts/place_separation_study.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt

Runs session 13's service order once (``RerankScorer`` with the service's defaults then: 50 + 25 candidates
by ring key, lateral views, ring-key fusion, descriptor term 0.3, BEV term 2; since session 14 the service
re-ranks 75 + 25, the ring-key ones as distinct places too, see scripts/candidate_pool_study.py) and keeps
every query's scores. Each
separation ``r`` of ``--separations`` then re-orders the re-ranked candidates exactly as the eval and the
service do (``model.evaluate.separated_scores``: candidates within ``r`` m of a better one, by the database
frames' poses, come after the others) and scores the order with the eval's protocol
(``model.evaluate.evaluate_scorer``), one line per separation; ``r = 0`` is the order without it. Recall@1
and F1max cannot change (the best candidate stays first); Recall@1% and AR@N can, either way: a wrong frame
can suppress a right one within ``r`` of it. ``--save`` keeps the per-query scores in an .npz and
``--load`` reads one instead of running the order again.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


class SeparatedScorer:
    """Stored service-order scores, with ``separated_scores`` applied to each query's re-ranked candidates."""

    def __init__(self, name: str, scores: dict, tops: dict, poses: np.ndarray, separation_m: float) -> None:
        self.name, self.stored, self.tops = name, scores, tops
        self.poses, self.separation_m = poses, separation_m

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        from model.evaluate import separated_scores

        scores, top = self.stored[query].copy(), self.tops[query]
        if self.separation_m > 0 and len(top):
            scores[top] = separated_scores(scores[top], self.poses[database[top], :3, 3], self.separation_m)
        return scores


def main() -> None:
    from tqdm import tqdm

    from model.evaluate import EvalConfig, RerankScorer, build_scorers, evaluate_scorer, ground_truth
    from model.rerank import BEV_WEIGHT, DESCRIPTOR_WEIGHT, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--checkpoint", type=Path, default=Path("model/weights/cctnet.pt"))
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--separations", default="0,2,5,10,15,20,30,50")
    ap.add_argument("--rotate-queries", action="store_true")
    ap.add_argument("--candidate-separation", type=float, default=0.0,
                    help="RerankScorer(candidate_separation_m=): distinct places among the candidates")
    ap.add_argument("--save", type=Path)
    ap.add_argument("--load", type=Path)
    ap.add_argument("--out", type=Path, help="a JSON summary")
    ap.add_argument("--top1", type=Path, help="JSON of the last separation's top-1 rows (bev_yaw_study.py)")
    args = ap.parse_args()

    config = EvalConfig(rotate_queries=args.rotate_queries)
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    first = config.exclusion + 1
    if args.load:
        arrays = np.load(args.load)
        queries = [int(q) for q in arrays["queries"]]
        stored = {q: arrays[f"scores_{q}"] for q in queries}
        tops = {q: arrays[f"top_{q}"] for q in queries}
    else:
        base = build_scorers(seq, config, [("model", args.checkpoint)], [], progress=False)[0]
        service = RerankScorer(base, 50, ring_key=True, lateral_offsets_m=LATERAL_OFFSETS_M,
                               lateral_penalty=LATERAL_PENALTY_PER_M, ring_key_candidates=25,
                               descriptor_weight=DESCRIPTOR_WEIGHT, bev_weight=BEV_WEIGHT,
                               candidate_separation_m=args.candidate_separation)
        stored, tops = {}, {}
        for query in tqdm(range(first, len(seq)), desc="service order", unit="query"):
            database = np.arange(0, query - config.exclusion)
            descriptor = np.asarray(base.scores(query, database), dtype=np.float64)
            tops[query] = service.candidate_positions(query, database, descriptor)
            stored[query] = service.scores(query, database)
        if args.save:
            np.savez_compressed(args.save, queries=np.array(sorted(stored)),
                                **{f"scores_{q}": stored[q] for q in stored},
                                **{f"top_{q}": tops[q] for q in tops})
    rows, result = [], None
    for separation in [float(r) for r in args.separations.split(",")]:
        scorer = SeparatedScorer(f"places {separation:g} m", stored, tops, seq.poses, separation)
        result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
        rows.append({"separation_m": separation, "recall_at_1": result.recall_at_1,
                     "recall_at_1pct": result.recall_at_1pct, "ar_5": result.ar[4], "ar_10": result.ar[9],
                     "f1_max": result.f1_max})
        print(f"separation {separation:4g} m: R@1 {result.recall_at_1:.4f}  "
              f"R@1% {result.recall_at_1pct:.4f}  "
              f"AR@5 {result.ar[4]:.4f}  AR@10 {result.ar[9]:.4f}  F1max {result.f1_max:.4f}", flush=True)
    if args.top1 and result is not None:
        args.top1.write_text(json.dumps(result.top1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "rotate_queries": args.rotate_queries,
                                        "candidate_separation_m": args.candidate_separation, "rows": rows},
                                       indent=1))


if __name__ == "__main__":
    main()
