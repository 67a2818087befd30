"""Can a network fit one fixed batch under a given loss? A quick check of the optimisation, not a benchmark.

    python scripts/overfit_one_batch.py --loss overlap          # Eq. 9 with Sim of Eq. 11
    python scripts/overfit_one_batch.py --loss overlap_cosine   # Eq. 9 regressing max(cos, 0)

Draws one batch (6 queries + 6 references) from the training sampler on ``--split`` with the settings of
``--config``, trains the model on that batch alone and prints the loss and, at the end, the eval-mode
similarity matrix next to the overlap labels. Under Eq. 11 the descriptors split into two antipodal
clusters (similarities 0 or 1) and the loss stalls; with max(cos, 0) it goes to ~0.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> None:
    import torch

    from model.cctnet import CCTNetConfig, build_model, prepare_input
    from model.losses import overlap_cosine_loss, overlap_regression_loss, similarity
    from model.train import BatchSampler, TrainConfig, load_split, prepare_sequence, resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loss", choices=("overlap", "overlap_cosine"), default="overlap_cosine")
    ap.add_argument("--config", default="configs/cctnet_12towns.json")
    ap.add_argument("--split", default="datasets/val")
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = TrainConfig.from_file(args.config, {"train": [args.split], "progress": False})
    spec = resolve_spec(cfg.lidar)
    seqs = [prepare_sequence(s, cfg, False) for s in load_split(args.split, spec, Path(cfg.cache_dir), False)]
    q, r, overlap, _ = BatchSampler(seqs, cfg, np.random.default_rng(args.seed)).sample()
    torch.manual_seed(args.seed)
    net = build_model(CCTNetConfig.from_dict({"height": spec.beams, "width": spec.width, **cfg.model}))
    optimiser = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    x, target = prepare_input(np.concatenate([q, r])), torch.from_numpy(overlap)
    loss_fn = overlap_regression_loss if args.loss == "overlap" else overlap_cosine_loss
    t0 = time.perf_counter()
    for step in range(args.steps + 1):
        d = net(x)
        loss = loss_fn(d[: cfg.batch], d[cfg.batch:], target, reduction="mean")
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if step % 20 == 0:
            print(f"step {step:4d}  loss {loss.item():.4f}  {time.perf_counter() - t0:.0f} s", flush=True)
    net.eval()
    with torch.no_grad():
        d = net(x)
        sim = similarity(d[: cfg.batch], d[cfg.batch:]).numpy()
    np.set_printoptions(precision=2, suppress=True)
    print("overlap labels (queries x references)\n", overlap)
    print("eval-mode Sim of Eq. 11, (cos + 1) / 2\n", sim)


if __name__ == "__main__":
    main()
