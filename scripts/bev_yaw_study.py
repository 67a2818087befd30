"""Which yaw should a hit carry when the BEV term is on: the range-image alignment's, BEV's, or a switch?

    python scripts/bev_yaw_study.py --split datasets/val_city_s3 --npz runs/bev_s3_cell2.npz

Reads the per-query arrays that ``scripts/bev_rerank_study.py --save`` wrote for the split, takes each
query's top-1 in the order ``fused + w * bev`` (``--bev-weight``, the service's 2 by default), and for the
correct ones compares with the true relative yaw (``model.metrics.relative_yaw_deg``): the alignment's yaw
(``model.rerank.align_lateral`` with the service's lateral views), BEV's own (``BevMatch.relative_yaw_deg``),
and ``model.rerank.combined_yaw`` at each ``--switches`` threshold. Prints median / mean error and the
count of half-turn flips (error > 170 deg) for each, one line each. ``--top1 FILE`` takes the pairs from a
JSON list of the eval's top-1 rows (``MethodResult.top1``: query, match, correct) instead of the .npz.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

FLIP_DEG = 170.0


def correct_pairs(args: argparse.Namespace, gt, exclusion: int) -> list[tuple[int, int]]:
    """(query, top-1) of every query whose top-1 is a true match, from --top1 or from --npz."""
    if args.top1:
        return [(int(r["query"]), int(r["match"])) for r in json.loads(args.top1.read_text()) if r["correct"]]
    if args.npz is None:
        raise SystemExit("give --npz or --top1")
    arrays = np.load(args.npz)
    pairs = []
    for query in (int(q) for q in arrays["queries"]):
        database = np.arange(0, query - exclusion)
        if not gt.has_match(query, database):
            continue
        top, fused, score = arrays[f"top_{query}"], arrays[f"fused_{query}"], arrays[f"bev_{query}"]
        match = int(database[top[int(np.argmax(fused + args.bev_weight * score))]])
        if gt.is_match(query, np.array([match]))[0]:
            pairs.append((query, match))
    return pairs


def main() -> None:
    from model import metrics
    from model.bev import BevConfig, occupancy, raised_points, register
    from model.evaluate import EvalConfig, ground_truth, query_shifts
    from model.rerank import BEV_WEIGHT, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M, align_lateral, combined_yaw
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--npz", type=Path, help="written by bev_rerank_study.py --save")
    ap.add_argument("--top1", type=Path, help="JSON list of the eval's top-1 rows, instead of --npz")
    ap.add_argument("--bev-weight", type=float, default=BEV_WEIGHT)
    ap.add_argument("--switches", default="5,10,15,20,30,45,90", help="comma list of thresholds, degrees")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--rotate-queries", action="store_true", help="roll each query by the eval's random yaw "
                    "(model.evaluate.query_shifts), as candidate_pool_study.py --rotate-queries did")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    config = EvalConfig(rotate_queries=args.rotate_queries)
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    bev_config = BevConfig()
    query_columns = query_shifts(seq, config)
    alignment, bev, true = [], [], []
    for query, match in correct_pairs(args, gt, config.exclusion):
        q_img = np.asarray(seq.ranges[query], dtype=np.float32)
        turn_deg = 0.0
        if query_columns is not None:
            q_img = np.roll(q_img, int(query_columns[query]), axis=1)
            turn_deg = float(query_columns[query]) * seq.spec.column_deg  # model.evaluate.evaluate_scorer's
        m_img = np.asarray(seq.ranges[match], dtype=np.float32)
        alignment.append(align_lateral(q_img, m_img[None], seq.spec, LATERAL_OFFSETS_M,
                                       LATERAL_PENALTY_PER_M)[0][0])
        grid = occupancy(raised_points(m_img, seq.spec, bev_config.raised_m), bev_config)
        bev.append(register(raised_points(q_img, seq.spec, bev_config.raised_m), grid[None],
                            bev_config).relative_yaw_deg[0])
        true.append(float(metrics.wrap_degrees(metrics.relative_yaw_deg(seq.poses[query], seq.poses[match])
                                               - turn_deg)))
    alignment, bev, true = np.array(alignment), np.array(bev), np.array(true)
    rows = []

    def report(label: str, estimated: np.ndarray) -> None:
        error = metrics.yaw_errors(estimated, true)
        rows.append({"yaw": label, "median_deg": float(np.median(error)), "mean_deg": float(error.mean()),
                     "flips": int((error > FLIP_DEG).sum())})
        print(f"{label:22s} median {np.median(error):6.2f}  mean {error.mean():6.2f} deg  flips "
              f"{int((error > FLIP_DEG).sum())}/{len(error)}")

    print(f"{args.split}: {len(true)} correct top-1 matches at BEV weight {args.bev_weight:g}")
    report("alignment", alignment)
    report("bev", bev)
    for switch in (float(s) for s in args.switches.split(",")):
        report(f"switch at {switch:g} deg", combined_yaw(alignment, bev, switch))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "rotate_queries": args.rotate_queries,
                                        "bev_weight": args.bev_weight,
                                        "pairs": len(true), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
