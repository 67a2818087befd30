"""Val-only study: would the second stage gain from the descriptor's own similarity in its fused score?

    python scripts/fusion_weight_sweep.py --split datasets/val --checkpoint runs/v6_shipped/cctnet.pt

The service re-ranks the descriptor's 50 best candidates by ``rerank.fused_score`` (alignment minus the
scaled ring-key distance), which ignores the descriptor's similarity among them. For each counted query this
computes the three terms once, then prints Recall@1 (the evaluation protocol's) of
``fused_score + w * similarity`` for a grid of ``w`` (w = 0 is the service's order). Run it on validation
splits only: it is for choosing ``w``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CANDIDATES = 50
WEIGHTS = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0)


def main() -> None:
    from tqdm import tqdm

    from model.checkpoint import load_model
    from model.evaluate import EvalConfig, NetworkScorer, RerankScorer, ground_truth
    from model.rerank import align, fused_score
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True, help="a validation split (dataset root)")
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--cache", default="runs/cache")
    args = ap.parse_args()

    config = EvalConfig()
    spec = resolve_spec("HDL-64E")
    seq = cache_sequence(find_sequences(args.split)[0], spec, args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    base = NetworkScorer(load_model(args.checkpoint), seq, config, progress=False)
    keys = RerankScorer(base, CANDIDATES, ring_key=True).ring_keys  # the eval's own ring keys
    hits = {w: 0 for w in WEIGHTS}
    counted = 0
    for q in tqdm(range(config.exclusion + 1, len(seq)), desc="queries", unit="query"):
        db = np.arange(0, q - config.exclusion)
        if not gt.has_match(q, db):
            continue
        counted += 1
        similarity = np.asarray(base.scores(q, db), dtype=np.float64)
        top = np.argsort(-similarity, kind="stable")[:CANDIDATES]
        _, alignment = align(np.asarray(seq.ranges[q], dtype=np.float32), np.asarray(seq.ranges[db[top]]))
        fused = fused_score(alignment, np.linalg.norm(keys[db[top]] - keys[q], axis=1))
        for w in WEIGHTS:
            best = db[top[int(np.argmax(fused + w * similarity[top]))]]
            hits[w] += bool(gt.is_match(q, np.array([best]))[0])
    gt.save()
    print(f"{args.split} {args.checkpoint}: {counted} counted queries")
    for w in WEIGHTS:
        print(f"w = {w:<5} Recall@1 {hits[w] / counted:.3f}")


if __name__ == "__main__":
    main()
