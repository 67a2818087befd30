"""Ship a val-selected training checkpoint as the bundled model, with its test metrics in the metadata.

    python scripts/ship_model.py runs/cctnet_18towns_ft/best.pt \
        --test-results results/eval/00/results.json --method "CCTNet, 18 towns"

Stores fp16 when every descriptor of ``--check-scans`` validation scans stays within cosine
``model.train.FP16_MIN_COSINE`` of the fp32 source (``model.train.ship_checkpoint``), else fp32. The
metadata gets the named method's first-stage test row (R@1, R@1%, F1max, yaw error) from a ``cctnet eval``
results.json, and the selection rule. Prints the file's size, sha256 and the fp16 check.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

DEFAULT_TARGET = Path("model/weights/cctnet.pt")
CHECK_SCANS = 24


def test_row(results: Path, method: str) -> dict[str, object]:
    """The named method's row of a ``cctnet eval`` results.json, reduced to the headline metrics."""
    from model.evaluation import method_row

    data = json.loads(results.read_text())
    try:
        row = method_row(data, method, results)
    except KeyError as err:
        raise SystemExit(err.args[0]) from None
    return {key: row.get(key) for key in ("recall_at_1", "recall_at_1pct", "f1_max", "queries_with_match",
                                          "yaw_error_median_deg")} | {"split": data.get("sequence")}


def main() -> None:
    from model.checkpoint import load_model
    from model.train import load_split, ship_checkpoint

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", type=Path, help="the val-selected checkpoint (runs/<name>/best.pt)")
    ap.add_argument("--test-results", type=Path, required=True, help="cctnet eval results.json of the source")
    ap.add_argument("--method", required=True, help="the source's method name in that results.json")
    ap.add_argument("--val", default="datasets/val", help="scans for the fp16 check")
    ap.add_argument("--check-scans", type=int, default=CHECK_SCANS)
    ap.add_argument("--out", type=Path, default=DEFAULT_TARGET)
    args = ap.parse_args()

    source = load_model(args.source)
    val = load_split(args.val, source.spec, Path("runs/cache"), False)[0]
    picks = np.linspace(0, len(val) - 1, args.check_scans).round().astype(int)
    images = val.ranges[picks].astype(np.float32)
    val_r1 = source.meta.get("val_metrics", {}).get("val_recall_at_1")
    extra = {"test_metrics": test_row(args.test_results, args.method),
             "selected_by": f"validation Recall@1 ({val_r1:.3f} at step {source.meta.get('steps')})"}
    info = ship_checkpoint(args.source, args.out, extra, images)
    print(json.dumps({"target": str(args.out), **info}, indent=2))


if __name__ == "__main__":
    main()
