"""Near pairs against far pairs on a real sequence with odometry poses: AUC of each descriptor's similarity.

Every pair of frames whose sensor positions lie within ``--near`` metres counts as a positive and every pair
at least ``--far`` metres apart as a negative (pairs in between are left out); the AUC is the probability
that a positive pair scores above a negative one (ties count half). On ``kitti_raw_0005`` (154 scans, 72 m
of street, poses from ``scripts/real_odometry.py``) this is issue 36's real HDL-64E check; the street has
no revisit, so the near pairs are consecutive frames.

    python -m scripts.real_pair_auc datasets/generalise/real/kitti_raw_0005 \\
        --checkpoint shipped=model/weights/cctnet.pt --checkpoint new=runs/cctnet_generalise/best.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

NEAR_M: float = 3.0
FAR_M: float = 20.0


def auc(positive: np.ndarray, negative: np.ndarray) -> float:
    """P(a positive score > a negative score), ties counted half (the Mann-Whitney statistic)."""
    scores = np.concatenate([positive, negative])
    order = scores.argsort(kind="mergesort")
    ranks = np.empty(len(scores))
    ranks[order] = np.arange(1, len(scores) + 1)
    for value in np.unique(scores[np.diff(np.sort(scores), prepend=np.nan) == 0]):  # average tied ranks
        tied = scores == value
        ranks[tied] = ranks[tied].mean()
    n_pos, n_neg = len(positive), len(negative)
    return float((ranks[:n_pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def pair_masks(poses: np.ndarray, near: float, far: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j) of every pair i < j, and which of them are near and far."""
    xyz = poses[:, :3, 3]
    i, j = np.triu_indices(len(xyz), k=1)
    dist = np.linalg.norm(xyz[i] - xyz[j], axis=1)
    return np.stack([i, j], 1), dist <= near, dist >= far


def main() -> None:
    from model.baselines.scan_context import ScanContext
    from model.checkpoint import load_model
    from model.range_image import get_preset
    from model.scan_cache import cache_sequence, find_sequences

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", help="a KITTI-layout sequence (or a root holding sequences/00)")
    parser.add_argument("--checkpoint", action="append", default=[], help="LABEL=PATH, repeatable")
    parser.add_argument("--near", type=float, default=NEAR_M)
    parser.add_argument("--far", type=float, default=FAR_M)
    parser.add_argument("--cache", default="runs/cache")
    parser.add_argument("--no-scan-context", action="store_true")
    args = parser.parse_args()

    seq_dir = find_sequences(args.root)[0]
    spec = get_preset("HDL-64E")
    seq = cache_sequence(seq_dir, spec, Path(args.cache), progress=False)
    images = np.asarray(seq.ranges, dtype=np.float32)
    pairs, near, far = pair_masks(seq.poses, args.near, args.far)
    print(f"{seq_dir}: {len(images)} scans, {near.sum()} pairs <= {args.near:g} m, "
          f"{far.sum()} pairs >= {args.far:g} m")
    for item in args.checkpoint:
        label, _, path = item.rpartition("=")
        model = load_model(path or item)
        if model.spec.shape != spec.shape:
            raise SystemExit(f"{path}: the model takes {model.spec.shape} images, not HDL-64E 64x900")
        desc = np.concatenate([model.encode(images[k:k + 16])[0] for k in range(0, len(images), 16)])
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        sim = (desc[pairs[:, 0]] * desc[pairs[:, 1]]).sum(1)
        print(f"{label or path}: AUC {auc(sim[near], sim[far]):.4f}  (cosine median near "
              f"{np.median(sim[near]):.3f}, far {np.median(sim[far]):.3f})")
    if not args.no_scan_context:
        sc = ScanContext(spec)
        grids = [sc.describe(img) for img in images]
        score = -np.array([sc.distance(grids[a], grids[b]) for a, b in pairs])
        print(f"scan_context: AUC {auc(score[near], score[far]):.4f}")


if __name__ == "__main__":
    main()
