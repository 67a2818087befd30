"""Do more re-ranked candidates lift Recall@1% of the service order?

    python scripts/candidate_pool_study.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt

Each configuration ``N/M/S`` is the service's order (``RerankScorer`` with the service's defaults: lateral
views, ring-key fusion, descriptor term, BEV term, distinct candidates at 2 m, distinct places at 50 m) with
``N`` candidates by descriptor and ``M`` by ring key, the ring-key ones chosen as distinct places at ``S`` m
(0 = the nearest ``M`` by ring key, as the service does now). A candidate's re-ranking score depends on it
and the query alone (``RerankScorer.candidate_scores``), so each query's candidates of every configuration
are scored once, together, and each configuration's order is then rebuilt from those scores exactly as
``RerankScorer.scores`` builds it. Per configuration the script prints the eval's metrics and the
candidate recall: the share of the queries with a match that have a true match among the candidates at all,
which bounds Recall@1% from above. ``--save`` keeps the scores in an .npz and ``--load`` reads one instead.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_CONFIGS = "50/25/0,75/25/0,100/25/0,50/50/0,75/50/0,100/50/0,50/25/2,75/25/2,100/25/2,50/50/2,75/50/2,100/50/2"


@dataclass(frozen=True)
class PoolConfig:
    descriptor: int
    ring_key: int
    ring_key_separation_m: float

    @property
    def label(self) -> str:
        return f"{self.descriptor}/{self.ring_key}/{self.ring_key_separation_m:g}"


def parse_configs(text: str) -> list[PoolConfig]:
    configs = []
    for item in text.split(","):
        n, m, s = item.split("/")
        configs.append(PoolConfig(int(n), int(m), float(s)))
    return configs


class PoolScorer:
    """One configuration's order, rebuilt from the stored descriptor scores and candidate scores."""

    def __init__(self, label: str, stored: dict, poses: np.ndarray, separation_m: float) -> None:
        self.name, self.stored, self.poses, self.separation_m = label, stored, poses, separation_m

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        from model.evaluate import RERANK_OFFSET, separated_scores

        descriptor, union, fused, top = self.stored[query]
        scores = descriptor.copy()
        if len(top):
            where = np.searchsorted(union, top)
            scores[top] = RERANK_OFFSET + separated_scores(fused[where], self.poses[database[top], :3, 3],
                                                           self.separation_m)
        return scores


def candidate_recall(gt, tops: dict, first: int, exclusion: int, n: int) -> float:
    from model.evaluate import first_correct

    found = counted = 0
    for query in range(first, n):
        database = np.arange(0, query - exclusion)
        if not gt.has_match(query, database):
            continue
        counted += 1
        found += first_correct(gt, query, database[tops[query]]) >= 0
    return found / max(1, counted)


def main() -> None:
    from tqdm import tqdm

    from model.evaluate import EvalConfig, RerankScorer, build_scorers, evaluate_scorer, ground_truth
    from model.rerank import (BEV_WEIGHT, CANDIDATE_SEPARATION_M, DESCRIPTOR_WEIGHT, LATERAL_OFFSETS_M,
                              LATERAL_PENALTY_PER_M, MIN_SEPARATION_M)
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--checkpoint", type=Path, default=Path("model/weights/cctnet.pt"))
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--configs", default=DEFAULT_CONFIGS, help="N/M/S,...: descriptor / ring-key candidates / "
                    "the ring-key candidates' separation in m")
    ap.add_argument("--rotate-queries", action="store_true")
    ap.add_argument("--save", type=Path)
    ap.add_argument("--load", type=Path)
    ap.add_argument("--out", type=Path, help="a JSON summary")
    args = ap.parse_args()

    configs = parse_configs(args.configs)
    config = EvalConfig(rotate_queries=args.rotate_queries)
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    first = config.exclusion + 1
    if args.load:
        arrays = np.load(args.load)
        saved = [str(label) for label in arrays["labels"]]
        configs = [c for c in configs if c.label in saved]
        queries = [int(q) for q in arrays["queries"]]
        stored = {c.label: {q: (arrays[f"descriptor_{q}"], arrays[f"union_{q}"], arrays[f"fused_{q}"],
                                arrays[f"top_{saved.index(c.label)}_{q}"]) for q in queries} for c in configs}
    else:
        base = build_scorers(seq, config, [("model", args.checkpoint)], [], progress=False)[0]
        scorers = [RerankScorer(base, c.descriptor, ring_key=True, lateral_offsets_m=LATERAL_OFFSETS_M,
                                lateral_penalty=LATERAL_PENALTY_PER_M, ring_key_candidates=c.ring_key,
                                descriptor_weight=DESCRIPTOR_WEIGHT, bev_weight=BEV_WEIGHT,
                                candidate_separation_m=CANDIDATE_SEPARATION_M,
                                ring_key_separation_m=c.ring_key_separation_m) for c in configs]
        stored = {c.label: {} for c in configs}
        arrays = {}
        for query in tqdm(range(first, len(seq)), desc="candidate pools", unit="query"):
            database = np.arange(0, query - config.exclusion)
            descriptor = np.asarray(base.scores(query, database), dtype=np.float64)
            tops = [s.candidate_positions(query, database, descriptor) for s in scorers]
            union = np.unique(np.concatenate(tops))
            fused = scorers[0].candidate_scores(query, database, union, descriptor)
            for c, top in zip(configs, tops):
                stored[c.label][query] = (descriptor, union, fused, top)
            arrays.update({f"descriptor_{query}": descriptor, f"union_{query}": union,
                           f"fused_{query}": fused,
                           **{f"top_{k}_{query}": top for k, top in enumerate(tops)}})
        if args.save:
            args.save.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(args.save, labels=np.array([c.label for c in configs]),
                                queries=np.array(sorted(stored[configs[0].label])), **arrays)
    rows = []
    for c in configs:
        scorer = PoolScorer(c.label, stored[c.label], seq.poses, MIN_SEPARATION_M)
        result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
        recall = candidate_recall(gt, {q: v[3] for q, v in stored[c.label].items()}, first, config.exclusion,
                                  len(seq))
        mean_candidates = float(np.mean([len(v[3]) for v in stored[c.label].values()]))
        rows.append({"config": c.label, "candidates_mean": mean_candidates, "candidate_recall": recall,
                     "recall_at_1": result.recall_at_1, "recall_at_1pct": result.recall_at_1pct,
                     "ar_5": result.ar[4], "ar_10": result.ar[9], "f1_max": result.f1_max})
        print(f"{c.label:>10}: candidates {mean_candidates:6.1f}  candidate recall {recall:.4f}  "
              f"R@1 {result.recall_at_1:.4f}  R@1% {result.recall_at_1pct:.4f}  AR@5 {result.ar[4]:.4f}  "
              f"AR@10 {result.ar[9]:.4f}  F1max {result.f1_max:.4f}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "rotate_queries": args.rotate_queries,
                                        "place_separation_m": MIN_SEPARATION_M, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
