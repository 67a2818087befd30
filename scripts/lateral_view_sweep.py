"""Re-ranking with lateral views of the query: which offsets and which penalty (model/rerank.py).

    python scripts/lateral_view_sweep.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt

Runs the service's order (descriptor, its 50 best candidates re-ranked by the range-image alignment fused
with the ring-key distance) with the query also seen from sensor positions moved sideways
(``model.rerank.lateral_views``): each candidate keeps its best alignment over the views, minus
``penalty`` per metre of offset. The alignments over every offset in use are computed once; every
variant (a subset of the offsets, a penalty) is then scored by ``model.evaluate.evaluate_scorer``, the
eval's own protocol. Prints Recall@1, Recall@1%, and for the correct top-1 matches the yaw error median,
mean and the count of half-turn flips, one line a variant; the first line is the order without lateral
views. The descriptor term (``--descriptor-weights``; the service's default 0.3 since session 11) is off
unless given.

``--descriptor-views 0,-3.6,3.6`` also moves the first stage: the query's views are encoded by the network
and each frame is scored by its best similarity over them, before the 50 candidates are taken.
``--variant 0,-3.6,3.6@0.005`` scores only that variant (after the order without lateral views), and
``--ring-key-weights 0.25,0.5`` scores each variant at each ring-key weight. ``--candidates`` sets the
descriptor's candidate count, and ``--ring-key-candidates R`` adds the R frames nearest by ring key.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np

CANDIDATES = 50
VARIANTS_M = ((0.0,), (0.0, -1.8, 1.8), (0.0, -3.6, 3.6), (0.0, -1.8, 1.8, -3.6, 3.6),
              (0.0, -1.8, 1.8, -3.6, 3.6, -5.4, 5.4))
PENALTIES = (0.0, 0.005, 0.01, 0.02)
FLIP_DEG = 170.0


class PrecomputedScorer:
    """Scores built from stored per-query alignments, in ``RerankScorer``'s form (candidates above the
    rest by ``RERANK_OFFSET``)."""

    def __init__(self, name: str, descriptor: dict, ordered: dict) -> None:
        self.name, self.descriptor, self.ordered = name, descriptor, ordered

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        from model.evaluate import RERANK_OFFSET

        top, fused = self.ordered[query]
        scores = self.descriptor[query].copy()
        scores[top] = RERANK_OFFSET + fused
        return scores


def encode_views(base, seq, offsets_m: tuple[float, ...]) -> np.ndarray:
    """Descriptors ``[N, len(offsets_m), D]`` of every frame's ``lateral_views``, with ``base``'s model."""
    from tqdm import tqdm

    from model.rerank import lateral_views

    out = np.zeros((len(seq), len(offsets_m), base.db.shape[1]), dtype=np.float32)
    for i in tqdm(range(len(seq)), desc="encode views", unit="frame"):
        out[i] = base.model.encode(lateral_views(np.asarray(seq.ranges[i], dtype=np.float32), seq.spec,
                                                 offsets_m))[0]
    return out


def scan_contexts(seq):
    """Scan Context grids of every frame (``.grids``) and the method's own distance (``.distance``)."""
    from tqdm import tqdm

    from model.baselines.scan_context import ScanContext

    method = ScanContext(seq.spec)
    method.grids = [method.describe(np.asarray(seq.ranges[i], dtype=np.float32))
                    for i in tqdm(range(len(seq)), desc="scan context", unit="scan")]
    return method


def main() -> None:
    from tqdm import tqdm

    from model import metrics
    from model.evaluate import (
        EvalConfig,
        RerankScorer,
        build_scorers,
        evaluate_scorer,
        first_correct,
        ground_truth,
    )
    from model.rerank import RING_KEY_SCALE, RING_KEY_WEIGHT, align, lateral_views, parse_lateral_offsets
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True, help="dataset root")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--out", type=Path, help="write the table as JSON here")
    ap.add_argument("--descriptor-views", default="0", help="comma list of lateral offsets (metres) whose "
                    "views of the query are also encoded; the first stage then scores each frame by its best "
                    "similarity over those views [0: the query as taken, the service's first stage]")
    ap.add_argument("--variant", help="OFFSETS@PENALTY: score only this variant, e.g. 0,-3.6,3.6@0.005")
    ap.add_argument("--ring-key-weights", default=None, help="comma list: score every variant at each of "
                    "these ring-key weights [the shipped RING_KEY_WEIGHT]")
    ap.add_argument("--descriptor-weights", default="0", help="comma list: also add this weight times the "
                    "candidate's descriptor similarity (Eq. 11) to the fused score [0]")
    ap.add_argument("--scan-context-weights", default="0", help="comma list: also take off this weight times "
                    "the Scan Context distance of query and candidate [0]")
    ap.add_argument("--candidates", type=int, default=CANDIDATES, help="descriptor candidates [50]")
    ap.add_argument("--ring-key-candidates", type=int, default=0, help="also re-rank this many frames "
                    "nearest by ring key (Scan Context's candidate stage) that are not candidates yet [0]")
    args = ap.parse_args()
    descriptor_offsets = parse_lateral_offsets(args.descriptor_views)
    variants = [(offsets, penalty) for offsets in VARIANTS_M
                for penalty in (PENALTIES if len(offsets) > 1 else (0.0,))]
    if args.variant:
        offsets_text, _, penalty_text = args.variant.partition("@")
        variants = [((0.0,), 0.0), (parse_lateral_offsets(offsets_text), float(penalty_text or 0.0))]
    grid = tuple(dict.fromkeys(o for offsets, _ in variants for o in offsets))  # the views to align
    ring_key_weights = ([float(w) for w in args.ring_key_weights.split(",")] if args.ring_key_weights
                        else [RING_KEY_WEIGHT])
    descriptor_weights = [float(w) for w in args.descriptor_weights.split(",")]
    scan_context_weights = [float(w) for w in args.scan_context_weights.split(",")]
    weights = [(r, d, c) for r in ring_key_weights for d in descriptor_weights for c in scan_context_weights]

    config = EvalConfig()
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    base = build_scorers(seq, config, [("model", args.checkpoint)], [], progress=False)[0]
    # the re-ranked set, chosen as the eval chooses it (RerankScorer.candidate_positions)
    chooser = RerankScorer(base, args.candidates, ring_key=True, ring_key_candidates=args.ring_key_candidates)
    contexts = scan_contexts(seq) if any(c for c in scan_context_weights) else None
    sc_distance = {}
    view_descriptors = encode_views(base, seq, descriptor_offsets) if descriptor_offsets != (0.0,) else None
    descriptor, top_ids, peaks, yaws, distance, in_top = {}, {}, {}, {}, {}, []
    for query in tqdm(range(config.exclusion + 1, len(seq)), desc="lateral views", unit="query"):
        database = np.arange(0, query - config.exclusion)
        if view_descriptors is None:
            scores = np.asarray(base.scores(query, database), dtype=np.float64)
        else:  # Eq. 11 of the best view
            scores = 0.5 * ((base.db[database] @ view_descriptors[query].T).max(axis=1) + 1.0)
        top = chooser.candidate_positions(query, database, scores)
        candidates = np.asarray(seq.ranges[database[top]])
        image = np.asarray(seq.ranges[query], dtype=np.float32)
        per_view = [align(view, candidates) for view in lateral_views(image, seq.spec, grid)]
        descriptor[query], top_ids[query] = scores, top
        yaws[query] = np.array([y for y, _ in per_view])
        peaks[query] = np.array([p for _, p in per_view])
        distance[query] = np.linalg.norm(chooser.ring_keys[database[top]] - chooser.ring_keys[query], axis=1)
        if contexts is not None:
            sc_distance[query] = np.array([contexts.distance(contexts.grids[query], contexts.grids[c])
                                           for c in database[top]])
        if gt.has_match(query, database):
            in_top.append(first_correct(gt, query, database[top]) >= 0)
    print(f"first stage ({args.descriptor_views}; {args.candidates} + {args.ring_key_candidates} by ring "
          f"key): a true match among the candidates for {np.mean(in_top):.4f} of {len(in_top)} queries "
          "with one")

    rows = []
    for (offsets, penalty), (weight, descriptor_weight, sc_weight) in itertools.product(variants, weights):
        views = [grid.index(o) for o in offsets]
        ordered, chosen_yaw = {}, {}
        for query in descriptor:
            adjusted = peaks[query][views] - penalty * np.abs(np.array(offsets))[:, None]
            best = adjusted.argmax(axis=0)
            columns = np.arange(adjusted.shape[1])
            fused = adjusted[best, columns] - weight * distance[query] / RING_KEY_SCALE
            if descriptor_weight:
                fused = fused + descriptor_weight * descriptor[query][top_ids[query]]
            if sc_weight:
                fused = fused - sc_weight * sc_distance[query]
            ordered[query] = (top_ids[query], fused)
            chosen_yaw[query] = dict(zip(top_ids[query].tolist(), yaws[query][views][best, columns],
                                         strict=True))
        name = f"offsets {offsets} penalty {penalty:g} ring key {weight:g}"
        if descriptor_weight or sc_weight:
            name += f" descriptor {descriptor_weight:g} scan context {sc_weight:g}"
        scorer = PrecomputedScorer(name, descriptor, ordered)
        result = evaluate_scorer(scorer, seq, gt, config, with_yaw=False)
        good = [(r["query"], r["match"]) for r in result.top1 if r["correct"]]
        estimated = np.array([chosen_yaw[q][m] for q, m in good])
        pairs = np.array(good, dtype=np.int64)
        true = metrics.relative_yaw_deg(seq.poses[pairs[:, 0]], seq.poses[pairs[:, 1]])
        error = metrics.yaw_errors(estimated, true)
        row = {"offsets_m": list(offsets), "penalty_per_m": penalty, "ring_key_weight": weight,
               "descriptor_weight": descriptor_weight, "scan_context_weight": sc_weight,
               "recall_at_1": result.recall_at_1,
               "recall_at_1pct": result.recall_at_1pct, "correct": len(good),
               "yaw_median_deg": float(np.median(error)), "yaw_mean_deg": float(error.mean()),
               "flips": int((error > FLIP_DEG).sum())}
        rows.append(row)
        print(f"{name:60s} R@1 {row['recall_at_1']:.4f}  R@1% {row['recall_at_1pct']:.4f}  yaw median "
              f"{row['yaw_median_deg']:.2f} mean {row['yaw_mean_deg']:.2f} deg  flips {row['flips']}/"
              f"{row['correct']}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "checkpoint": str(args.checkpoint),
                                        "descriptor_views_m": list(descriptor_offsets),
                                        "true_match_in_candidates": float(np.mean(in_top)),
                                        "candidates": args.candidates,
                                        "ring_key_candidates": args.ring_key_candidates,
                                        "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
