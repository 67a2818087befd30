"""Validation Recall@1 against the training step for several runs, on one plot.

    python -m scripts.val_curves --log "baseline=runs/ablation_baseline/log.csv" \
        --log "+ CCM=runs/ablation_ccm/log.csv" --png val_curves.png

Each ``--log`` is ``LABEL=CSV`` with a run's CSV log (``cctnet train`` writes it as ``log.csv``). The runs
must have been validated at the same steps, so that the curves share one axis; the values are also printed.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def val_points(log_path: Path) -> tuple[list[int], list[float]]:
    """The (steps, validation Recall@1) rows of a run's CSV log: those where validation ran."""
    from model.train import read_log

    _, _, steps, recalls = read_log(log_path)
    return steps, recalls


def main(argv: list[str] | None = None) -> None:
    from model import plots

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", action="append", required=True, help="LABEL=CSV (repeat)")
    ap.add_argument("--png", required=True, type=Path)
    ap.add_argument("--title", default="validation Recall@1 during training")
    args = ap.parse_args(argv)
    series: dict[str, list[float]] = {}
    shared_steps: list[int] | None = None
    for entry in args.log:
        label, sep, path = entry.partition("=")
        if not sep:
            raise SystemExit(f"--log {entry!r}: expected LABEL=CSV")
        steps, recalls = val_points(Path(path))
        if shared_steps is not None and steps != shared_steps:
            raise SystemExit(f"--log {label!r}: validated at steps {steps}, the first run at {shared_steps}")
        shared_steps = steps
        series[label] = recalls
        print(f"{label:<28} " + "  ".join(f"{s}: {r:.3f}" for s, r in zip(steps, recalls, strict=True)))
    plots.bar_sweep(shared_steps or [], series, args.png, xlabel="step", ylabel="validation Recall@1",
                    title=args.title)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
