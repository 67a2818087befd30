"""Validation-protocol Recall@1 of a checkpoint on a training sequence and on the val split.

    python scripts/recall_on_training_data.py runs/cctnet_cos_all/best.pt

Low Recall@1 on the frames the network was trained on means it underfits (the loss or the budget is the
limit), high there and low on val means it overfits (data or augmentation is).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    import torch

    from model.checkpoint import load_model
    from model.train import NetEncoder, TrainConfig, load_split, validate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--splits", nargs="+", default=["datasets/train", "datasets/val"])
    ap.add_argument("--cache", default="runs/cache")
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.checkpoint)
    encoder = NetEncoder(model.net, model.spec, "cpu", "checked")
    config = TrainConfig(progress=False, cache_dir=args.cache)
    for root in args.splits:
        seq = load_split(root, model.spec, Path(args.cache), False)[0]
        scores = validate(encoder, [seq], config)
        print(f"{root} (first sequence, {len(seq)} frames): Recall@1 {scores['val_recall_at_1']:.3f}, "
              f"Recall@1% {scores['val_recall_at_1pct']:.3f}, {scores['val_queries']} queries", flush=True)


if __name__ == "__main__":
    main()
