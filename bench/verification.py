"""Cost and accuracy of the recogniser's verification stage (model/recognition/verification.py).

Cost: each query of a sequence is answered by the default profile over a ``MemoryIndex`` of the frames
more than ``--exclude-path-m`` of path before it, once without verification and once with the best
``verify_top`` hits verified, interleaved, in the same run; the keyframes' clouds are prepared per query,
as the service does (``verification_ms`` is what verification adds; ``with_over_without`` the ratio).

Accuracy of the clouds: for pairs of frames within ``--pair-radius-m`` the registration is run twice from
the same perturbed start (the true relative pose turned by 3 deg and moved by 1 m, as the BEV's cells
err): once on the range images as the store keeps them, unprojected (what the service registers), once on
the raw scans (``velodyne/*.bin``), each against the ground-truth relative pose.

Memory: the stored range image (service/codec.py) against a 0.5 m voxel cloud of float32 x, y, z.

Usage::

    python -m bench.verification --sequence DIR/sequences/00 [--queries 40] [--pairs 40] [--out PATH]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from bench.common import format_table, latency_stats, write_result


def _perturbed(true: np.ndarray) -> np.ndarray:
    a = np.radians(3.0)
    turn = np.eye(4)
    turn[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    turn[:2, 3] = [0.8, 0.6]
    return true @ turn


def main() -> None:
    import torch

    from model import PACKAGED_CHECKPOINT
    from model.checkpoint import load_model
    from model.evaluation.closures import pose_errors
    from model.evaluation.protocol import EvalConfig, database_of, path_lengths
    from model.formats import read_kitti_bin
    from model.recognition import Query, Recognizer, RecognizerConfig
    from model.recognition.memory import MemoryIndex, MemorySource, as_stored
    from model.recognition.verification import Verifier, _Prepared, scan_cloud
    from model.scan_cache import cache_sequence
    from service import codec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", required=True, help="a KITTI-layout sequence with poses and velodyne/")
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--pair-radius-m", type=float, default=8.0)
    ap.add_argument("--exclude-path-m", type=float, default=20.0)
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the encoder, untimed)")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    model = load_model(PACKAGED_CHECKPOINT)
    seq_dir = Path(args.sequence)
    seq = cache_sequence(seq_dir, model.spec, Path(args.cache))
    n = len(seq)
    descriptors = np.concatenate([model.encode(np.asarray(seq.ranges[lo:lo + 32], dtype=np.float32))[0]
                                  for lo in range(0, n, 32)])
    config = RecognizerConfig()
    recognizer = Recognizer(config)
    source = MemorySource(seq.ranges, seq.poses, seq.spec)
    source.verification_clouds = None  # no cache: every query prepares all its clouds (a cold service)
    ring_keys = source.all_ring_keys()
    path = path_lengths(seq.poses)
    protocol = EvalConfig(exclusion=0, exclude_path_m=args.exclude_path_m)
    queries = [i for i in range(n) if len(database_of(i, protocol, path))]
    rng = np.random.default_rng(0)
    queries = sorted(rng.choice(queries, min(args.queries, len(queries)), replace=False).tolist())
    without, with_, verify_ms = [], [], []
    for i in queries:
        index = MemoryIndex(descriptors, database_of(i, protocol, path), ring_keys)
        query = Query(as_stored(np.asarray(seq.ranges[i], dtype=np.float32)), descriptors[i], seq.spec)
        for verify, out in ((False, without), (True, with_)):
            start = time.perf_counter()
            found = recognizer.recognize(query, 10, index, source, yaw=False, verify=verify)
            out.append((time.perf_counter() - start) * 1000.0)
            if verify:
                verify_ms.append(found.stages_ms.get("verify", 0.0))
    cost = {"queries": len(queries), "database_frames_max": int(max(len(database_of(i, protocol, path))
                                                                     for i in queries)),
            "without_p50_ms": latency_stats(without).p50_ms, "with_p50_ms": latency_stats(with_).p50_ms,
            "verification_p50_ms": latency_stats(verify_ms).p50_ms,
            "verification_mean_ms": float(np.mean(verify_ms)),
            "with_over_without": latency_stats(with_).p50_ms / latency_stats(without).p50_ms,
            "verify_top": config.verify_top, "torch_threads": args.threads}

    # accuracy: stored range images against raw scans
    xyz = seq.poses[:, :3, 3]
    pairs = [(i, j) for i in range(n) for j in range(i)
             if np.linalg.norm(xyz[i] - xyz[j]) <= args.pair_radius_m
             and path[i] - path[j] > args.exclude_path_m]
    pairs = [pairs[k] for k in rng.choice(len(pairs), min(args.pairs, len(pairs)), replace=False)]
    files = sorted((seq_dir / "velodyne").glob("*.bin"))
    verifier = Verifier(config)
    errors: dict[str, list[tuple[float, float]]] = {"range_image": [], "raw": []}
    for q, k in pairs:
        true = np.linalg.solve(seq.poses[k], seq.poses[q])
        start = _perturbed(true)
        stored = [as_stored(np.asarray(seq.ranges[f], dtype=np.float32)) for f in (q, k)]
        clouds = [_Prepared(scan_cloud(img, seq.spec), config) for img in stored]
        errors["range_image"].append(pose_errors(verifier.register(clouds[0], clouds[1], start).pose, true))
        raw = []
        for f in (q, k):
            pts = read_kitti_bin(files[f])[:, :3].astype(np.float64)
            r = np.linalg.norm(pts, axis=1)
            raw.append(_Prepared(pts[(r > seq.spec.min_range) & (r < seq.spec.max_range)], config))
        errors["raw"].append(pose_errors(verifier.register(raw[0], raw[1], start).pose, true))
    accuracy = []
    for name, errs in errors.items():
        e = np.array(errs)
        accuracy.append({"clouds": name, "pairs": len(e), "t_median_m": float(np.median(e[:, 0])),
                         "t_p90_m": float(np.percentile(e[:, 0], 90)),
                         "r_median_deg": float(np.median(e[:, 1])),
                         "r_p90_deg": float(np.percentile(e[:, 1], 90))})

    # memory per keyframe
    sample = [as_stored(np.asarray(seq.ranges[f], dtype=np.float32)) for f in range(0, n, max(1, n // 20))]
    image_bytes = [len(codec.encode_range_image(img)) for img in sample]
    voxel_points = [len(_Prepared(scan_cloud(img, seq.spec), config).fine.points()) for img in sample]
    memory = {"stored_range_image_bytes_mean": float(np.mean(image_bytes)),
              "voxel_cloud_points_mean": float(np.mean(voxel_points)),
              "voxel_cloud_float32_bytes_mean": float(np.mean(voxel_points)) * 12,
              "extra_bytes_per_keyframe": 0}
    print(format_table([cost]))
    print(format_table(accuracy))
    print(format_table([memory]))
    path_out = write_result("verification", {"sequence": str(seq_dir), "cost": cost, "accuracy": accuracy,
                                             "memory": memory}, Path(args.out) if args.out else None)
    print(f"wrote {path_out}")


if __name__ == "__main__":
    main()
