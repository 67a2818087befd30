"""Maintainer command: the loop-closure threshold's sweep on validation worlds, and the value it chooses.

Prints, pooled over every sequence under each ``--split``, the accepted, false accepted, precision and
recall per threshold on the verified overlap (model/evaluation/calibration.py says how a query proposes its
closure and how the value is chosen). The chosen value is what ``accept_min_overlap``
(model/recognition/config.py ``ACCEPT_MIN_OVERLAP``) should hold. Validation worlds only.

Usage::

    cctnet sim --preset val --seed 0 --trajectory TRAJ --out /tmp/val_world
    python -m bench.calibrate_accept --split /tmp/val_world [--split ...] [--exclude-path-m 20]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    from model import PACKAGED_CHECKPOINT
    from model.checkpoint import load_model
    from model.evaluation.calibration import calibrate, format_sweep, sequence_cases
    from model.evaluation.closures import CLOSURE_RADIUS_M
    from model.evaluation.protocol import EvalConfig
    from model.scan_cache import cache_sequence, find_sequences

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", action="append", required=True, help="dataset root (sequences/NN), repeatable")
    ap.add_argument("--checkpoint", default=str(PACKAGED_CHECKPOINT))
    ap.add_argument("--exclusion", type=int, default=0, help="frames excluded before a query")
    ap.add_argument("--exclude-path-m", type=float, default=20.0, help="metres of path excluded before it")
    ap.add_argument("--radius-m", type=float, default=CLOSURE_RADIUS_M, help="a closure is true within this")
    ap.add_argument("--query-step", type=int, default=1, help="every N-th frame queries")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--out", default=None, help="also write the sweep as JSON here")
    args = ap.parse_args()

    spec = load_model(Path(args.checkpoint)).spec
    config = EvalConfig(exclusion=args.exclusion, exclude_path_m=args.exclude_path_m, criterion="distance")
    cases = []
    for split in args.split:
        for seq_dir in find_sequences(split):
            seq = cache_sequence(seq_dir, spec, Path(args.cache))
            found = sequence_cases(seq, config, Path(args.checkpoint), radius_m=args.radius_m,
                                   query_step=args.query_step)
            cases += found
            print(f"{seq_dir}: {len(found)} queries, {sum(c.has_revisit for c in found)} with a revisit "
                  f"within {args.radius_m:g} m")
    sweep, chosen = calibrate(cases)
    print(format_sweep(sweep, chosen))
    if args.out:
        false_scores = sorted((c.score for c in cases if np.isfinite(c.score) and not c.true), reverse=True)
        Path(args.out).write_text(json.dumps({"splits": args.split, "radius_m": args.radius_m,
                                              "exclude_path_m": args.exclude_path_m,
                                              "query_step": args.query_step, "queries": len(cases),
                                              "highest_false_scores": false_scores[:10], "sweep": sweep,
                                              "chosen": chosen}, indent=2))


if __name__ == "__main__":
    main()
