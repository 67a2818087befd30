"""How much do the yaw-invariant descriptors depend on the layout of a scan around the sensor?

Two measurements on one split (docs/evaluation.md, "Session 4"):

1. **Order-free vs layout-aware retrieval.** Recall@1 (the evaluation protocol) of Scan Context's ring key
   alone (the mean of each ring: which ranges are occupied, not in which direction) against full Scan
   Context (ring x sector grid compared at the best sector shift) and a network checkpoint.
2. **Block shuffle.** Each scan's range image is cut into ``--blocks`` azimuth sectors and the sectors are
   permuted at random. The scene's layout is destroyed while every local patch survives (except at the
   cuts). For the network we report the cosine between the descriptors of the original and the shuffled
   scan, next to the cosine of the original with its nearest true match and with a far frame; for Scan
   Context, the same three distances.

If the network's descriptor barely moves under the shuffle, it cannot tell apart two streets that hold the
same kinds of local patches in a different arrangement, which is what the wrong first hits look like.

    python scripts/layout_sensitivity.py --split datasets/val --checkpoint model/weights/cctnet.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

FAR_M: float = 100.0  # a "far" frame for the reference distances: at least this many metres away
NEAR_M: float = 5.0  # the "true match" reference: the nearest earlier frame within this distance


class RingKeyScorer:
    """Scan Context's ring key alone (yaw- and order-free): similarity = -Euclidean distance."""

    def __init__(self, keys: np.ndarray) -> None:
        self.name = "Scan Context ring key only (order-free)"
        self.keys = keys

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        return -np.linalg.norm(self.keys[database] - self.keys[query], axis=1)


def block_shuffle(image: np.ndarray, blocks: int, rng: np.random.Generator) -> np.ndarray:
    """The range image with its ``blocks`` azimuth sectors in a random order other than the identity."""
    parts = np.array_split(image, blocks, axis=1)
    order = rng.permutation(blocks)
    while np.array_equal(order, np.arange(blocks)):
        order = rng.permutation(blocks)
    return np.concatenate([parts[k] for k in order], axis=1)


def reference_pairs(positions: np.ndarray, count: int, rng: np.random.Generator,
                    exclusion: int) -> list[tuple[int, int, int]]:
    """(frame, a near earlier frame outside the exclusion window, a far frame) triples."""
    out = []
    for i in rng.permutation(np.arange(exclusion + 1, len(positions))):
        d = np.linalg.norm(positions[: i - exclusion] - positions[i], axis=1)
        near, far = np.nonzero(d < NEAR_M)[0], np.nonzero(d > FAR_M)[0]
        if len(near) and len(far):
            out.append((int(i), int(near[np.argmin(d[near])]), int(rng.choice(far))))
        if len(out) == count:
            break
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--split", default="datasets/val")
    parser.add_argument("--checkpoint", default="model/weights/cctnet.pt")
    parser.add_argument("--blocks", type=int, default=8)
    parser.add_argument("--samples", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", default="runs/cache")
    parser.add_argument("--out", default="results/layout_sensitivity.json")
    args = parser.parse_args()

    from model.baselines.scan_context import ScanContext
    from model.checkpoint import load_model
    from model.evaluate import EvalConfig, NetworkScorer, ScanContextScorer, evaluate_scorer, ground_truth
    from model.range_image import get_preset
    from model.scan_cache import cache_sequence, find_sequences

    rng = np.random.default_rng(args.seed)
    spec = get_preset("HDL-64E")
    seq = cache_sequence(find_sequences(args.split)[0], spec, Path(args.cache), progress=False)
    config = EvalConfig()
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    model = load_model(args.checkpoint)
    net = NetworkScorer(model, seq, config, name="CCTNet", progress=False)
    sc = ScanContextScorer(seq, config, progress=False)
    ring = RingKeyScorer(sc.keys)
    recall = {s.name: evaluate_scorer(s, seq, gt, config, with_yaw=False).recall_at_1
              for s in (net, sc, ring)}

    method = ScanContext(spec)
    triples = reference_pairs(seq.poses[:, :3, 3], args.samples, rng, config.exclusion)
    images = np.asarray(seq.ranges[[t[0] for t in triples]], dtype=np.float32)
    shuffled = np.stack([block_shuffle(img, args.blocks, rng) for img in images])
    d_orig, d_shuf = model.encode(images)[0], model.encode(shuffled)[0]
    cos = {"shuffled": (d_orig * d_shuf).sum(1),
           "near": np.array([net.db[i] @ net.db[n] for i, n, _ in triples]),
           "far": np.array([net.db[i] @ net.db[f] for i, _, f in triples])}
    sc_dist = {"shuffled": np.array([method.distance(sc.db[i], method.describe(s))
                                     for (i, _, _), s in zip(triples, shuffled, strict=True)]),
               "near": np.array([method.distance(sc.db[i], sc.db[n]) for i, n, _ in triples]),
               "far": np.array([method.distance(sc.db[i], sc.db[f]) for i, _, f in triples])}
    report = {"split": args.split, "checkpoint": args.checkpoint, "blocks": args.blocks,
              "samples": len(triples), "recall_at_1": recall,
              "network_cosine_mean": {k: float(v.mean()) for k, v in cos.items()},
              "scan_context_distance_mean": {k: float(v.mean()) for k, v in sc_dist.items()},
              "network_shuffled_above_near": float((cos["shuffled"] > cos["near"]).mean()),
              "scan_context_shuffled_below_near": float((sc_dist["shuffled"] < sc_dist["near"]).mean())}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
