"""Do more re-ranked candidates lift Recall@1% of the service order?

    python scripts/candidate_pool_study.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt

Each configuration ``N/M/S`` is the service's order (``RerankScorer`` with the service's defaults: lateral
views, ring-key fusion, descriptor term, BEV term, distinct candidates at 2 m, distinct places at 50 m) with
``N`` candidates by descriptor and ``M`` by ring key, the ring-key ones chosen as distinct places at ``S`` m
(0 = the nearest ``M`` by ring key, as the service did until session 14; it takes 75/25/2 since). A
candidate's re-ranking score depends on it
and the query alone (``RerankScorer.candidate_scores``), so each query's candidates of every configuration
are scored once, together, and each configuration's order is then rebuilt from those scores exactly as
``RerankScorer.scores`` builds it. Per configuration the script prints the eval's metrics and the
candidate recall: the share of the queries with a match that have a true match among the candidates at all,
which bounds Recall@1% from above. Each candidate's terms are stored, so ``--weights`` (ring key /
descriptor / BEV) re-fuses them on ``--weights-config`` (``model.evaluate.fuse_terms``) without scoring
again. ``--save`` keeps the scores in an .npz and ``--load`` reads one instead.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TERMS = ("alignment", "ring_key_distance", "descriptor", "bev")
DEFAULT_WEIGHTS = ",".join(f"{k:g}/{d:g}/{b:g}" for k in (0.25, 0.5, 1.0) for d in (0.0, 0.3, 0.6, 1.0)
                           for b in (1.0, 2.0, 4.0))
DEFAULT_CONFIGS = ",".join(f"{n}/{m}/{s}" for s in (0, 2) for m in (25, 50) for n in (50, 75, 100))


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
    """One configuration's order, rebuilt from the stored descriptor scores and candidate terms, fused with
    ``weights`` (ring key, descriptor, BEV, and optionally the verified overlap:
    ``model.evaluate.fuse_terms``; a term that is not stored counts as off)."""

    def __init__(self, label: str, stored: dict, poses: np.ndarray, separation_m: float,
                 weights: tuple[float, ...]) -> None:
        self.name, self.stored, self.poses, self.separation_m = label, stored, poses, separation_m
        self.weights = weights

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        from model.evaluate import RERANK_OFFSET, fuse_terms, separated_scores

        descriptor, union, terms, top = self.stored[query]
        scores = descriptor.copy()
        if len(top):
            where = np.searchsorted(union, top)
            fused = fuse_terms({name: term[where] for name, term in terms.items()}, *self.weights)
            scores[top] = RERANK_OFFSET + separated_scores(fused, self.poses[database[top], :3, 3],
                                                           self.separation_m)
        return scores


def parse_weights(text: str) -> list[tuple[float, float, float]]:
    """``K/D/B,...``: ring-key, descriptor and BEV weights."""
    weights = []
    for item in text.split(","):
        k, d, b = (float(v) for v in item.split("/"))
        weights.append((k, d, b))
    return weights


def candidate_recall(gt, tops: dict, exclusion: int) -> float:
    """Share of the queries of ``tops`` (query -> candidate positions) with a match that have one among
    their candidates."""
    from model.evaluate import first_correct

    found = counted = 0
    for query in sorted(tops):
        database = np.arange(0, query - exclusion)
        if not gt.has_match(query, database):
            continue
        counted += 1
        found += first_correct(gt, query, database[tops[query]]) >= 0
    return found / max(1, counted)


def evaluate_rows(seq, gt, config, stored: dict, labels: list[str], weights: list[tuple[float, float, float]],
                  separation_m: float) -> list[dict]:
    """One row per (configuration, weights): the eval's metrics and the candidate recall."""
    from model.evaluate import evaluate_scorer

    rows = []
    for label in labels:
        recall = candidate_recall(gt, {q: v[3] for q, v in stored[label].items()}, config.exclusion)
        mean_candidates = float(np.mean([len(v[3]) for v in stored[label].values()]))
        for weight in weights:
            scorer = PoolScorer(label, stored[label], seq.poses, separation_m, weight)
            result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
            rows.append({"config": label, "weights": "/".join(f"{w:g}" for w in weight),
                         "candidates_mean": mean_candidates, "candidate_recall": recall,
                         "recall_at_1": result.recall_at_1, "recall_at_1pct": result.recall_at_1pct,
                         "recall_at_1pct_sequence": result.recall_at_1pct_sequence,
                         "ar_5": result.ar[4], "ar_10": result.ar[9], "f1_max": result.f1_max,
                         "top1": result.top1})
            print(f"{label:>10} weights {rows[-1]['weights']:>12}: candidates {mean_candidates:6.1f}  "
                  f"candidate recall {recall:.4f}  R@1 {result.recall_at_1:.4f}  "
                  f"R@1% {result.recall_at_1pct:.4f}  R@1%seq {result.recall_at_1pct_sequence:.4f}  "
                  f"AR@5 {result.ar[4]:.4f}  AR@10 {result.ar[9]:.4f}  "
                  f"F1max {result.f1_max:.4f}", flush=True)
    return rows


def main() -> None:
    from model.evaluate import EvalConfig, ground_truth
    from model.rerank import BEV_WEIGHT, DESCRIPTOR_WEIGHT, MIN_SEPARATION_M, RING_KEY_WEIGHT
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--checkpoint", type=Path, default=Path("model/weights/cctnet.pt"))
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--configs", default=DEFAULT_CONFIGS,
                    help="N/M/S,...: descriptor / ring-key candidates / their separation in m")
    ap.add_argument("--weights", default=DEFAULT_WEIGHTS,
                    help="K/D/B,...: ring-key / descriptor / BEV weights scored on --weights-config")
    ap.add_argument("--weights-config", default="50/25/0",
                    help="the configuration the weight grid is scored on")
    ap.add_argument("--rotate-queries", action="store_true")
    ap.add_argument("--exclusion", type=int, default=EvalConfig().exclusion)
    ap.add_argument("--save", type=Path)
    ap.add_argument("--load", type=Path)
    ap.add_argument("--save-only", action="store_true", help="score nothing yet (with --save): for a split "
                    "that is to be scored only after a decision")
    ap.add_argument("--out", type=Path, help="a JSON summary")
    ap.add_argument("--top1", type=Path, help="JSON of --top1-config's top-1 rows at the service's weights "
                    "(scripts/bev_yaw_study.py)")
    ap.add_argument("--top1-config", default="75/25/2")
    args = ap.parse_args()

    configs = parse_configs(args.configs)
    config = EvalConfig(rotate_queries=args.rotate_queries, exclusion=args.exclusion)
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    if args.load:
        arrays = np.load(args.load)
        saved = [str(label) for label in arrays["labels"]]
        configs = [c for c in configs if c.label in saved]
        stored = {c.label: {} for c in configs}
        for q in (int(q) for q in arrays["queries"]):
            descriptor, union = arrays[f"descriptor_{q}"], arrays[f"union_{q}"]
            terms = {t: arrays[f"term_{t}_{q}"] for t in TERMS}
            for c in configs:
                stored[c.label][q] = (descriptor, union, terms, arrays[f"top_{saved.index(c.label)}_{q}"])
    else:
        stored = score_candidates(seq, config, args.checkpoint, configs, args.save)
        if args.save_only:
            return
    service_weights = (RING_KEY_WEIGHT, DESCRIPTOR_WEIGHT, BEV_WEIGHT)
    rows = evaluate_rows(seq, gt, config, stored, [c.label for c in configs], [service_weights],
                         MIN_SEPARATION_M)
    grid = [w for w in parse_weights(args.weights) if w != service_weights] if args.weights else []
    if grid and args.weights_config in stored:
        rows += evaluate_rows(seq, gt, config, stored, [args.weights_config], grid, MIN_SEPARATION_M)
    if args.top1:
        args.top1.write_text(json.dumps(next(r["top1"] for r in rows if r["config"] == args.top1_config)))
    for row in rows:
        del row["top1"]
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "rotate_queries": args.rotate_queries,
                                        "place_separation_m": MIN_SEPARATION_M,
                                        "service_weights": service_weights, "rows": rows}, indent=1))


def score_candidates(seq, config, checkpoint: Path, configs: list[PoolConfig], save: Path | None) -> dict:
    """Every query's candidates of every configuration (the service's second stage otherwise), scored once
    together; saved to ``save``."""
    from tqdm import tqdm

    from model.bev import MAX_SHIFT_M, RADIUS_M, YAW_STEPS
    from model.evaluate import RerankScorer, build_scorers
    from model.rerank import (
        BEV_WEIGHT,
        CANDIDATE_SEPARATION_M,
        DESCRIPTOR_WEIGHT,
        LATERAL_OFFSETS_M,
        LATERAL_PENALTY_PER_M,
    )

    base = build_scorers(seq, config, [("model", checkpoint)], [], progress=False)[0]
    scorers = [RerankScorer(base, c.descriptor, ring_key=True, ring_key_candidates=c.ring_key,
                            ring_key_separation_m=c.ring_key_separation_m,
                            lateral_offsets_m=LATERAL_OFFSETS_M, lateral_penalty=LATERAL_PENALTY_PER_M,
                            descriptor_weight=DESCRIPTOR_WEIGHT,
                            bev_weight=BEV_WEIGHT, candidate_separation_m=CANDIDATE_SEPARATION_M)
               for c in configs]
    stored: dict = {c.label: {} for c in configs}
    arrays: dict = {}
    for query in tqdm(range(config.exclusion + 1, len(seq)), desc="candidate pools", unit="query"):
        database = np.arange(0, query - config.exclusion)
        descriptor = np.asarray(base.scores(query, database), dtype=np.float64)
        tops = [s.candidate_positions(query, database, descriptor) for s in scorers]
        union = np.unique(np.concatenate(tops))
        terms = scorers[0].candidate_terms(query, database, union, descriptor)
        for c, top in zip(configs, tops, strict=True):
            stored[c.label][query] = (descriptor, union, terms, top)
        arrays.update({f"descriptor_{query}": descriptor, f"union_{query}": union,
                       **{f"term_{t}_{query}": terms[t] for t in TERMS},
                       **{f"top_{k}_{query}": top for k, top in enumerate(tops)}})
    if save:
        save.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(save, labels=np.array([c.label for c in configs]),
                            queries=np.array(sorted(stored[configs[0].label])),
                            bev_reach=np.array([RADIUS_M, MAX_SHIFT_M, YAW_STEPS]), **arrays)
    return stored


if __name__ == "__main__":
    main()
