"""Table 5 over several seeds: each row's metrics per seed, their mean, and a verdict for each step.

    python -m scripts.ablation_seeds \\
        --entry "baseline|0|docs/results/session22/test_ablation/results.json|baseline, 3000 steps" \\
        --entry "baseline|1|docs/results/session23/test_ablation/a_results.json|baseline s1, 3000 steps" ...

An entry is ``ROW|SEED|RESULTS_JSON|METHOD``: the method of that name in a ``cctnet eval`` results file.
Rows keep the order of their first entry; each step compares a row with the one before it, seed by seed.
The rule (set down in docs/evaluation.md, session 23): a step *helps* when every seed gains on the chosen
metric, *hurts* when every seed loses, and is *not resolved* otherwise (a tie counts as neither).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

METRICS = ("recall_at_1", "recall_at_1pct", "f1_max")
HEADERS = {"recall_at_1": "R@1", "recall_at_1pct": "R@1%", "f1_max": "F1max"}


@dataclass(frozen=True)
class Entry:
    """One evaluated checkpoint: a Table 5 row trained with one seed."""

    row: str
    seed: int
    results: Path
    method: str


def parse_entry(text: str) -> Entry:
    parts = text.split("|")
    if len(parts) != 4 or not all(p.strip() for p in parts):
        raise argparse.ArgumentTypeError(f"expected ROW|SEED|RESULTS_JSON|METHOD, got {text!r}")
    row, seed, results, method = (p.strip() for p in parts)
    try:
        seed_number = int(seed)
    except ValueError:
        raise argparse.ArgumentTypeError(f"seed must be an integer, got {seed!r}") from None
    return Entry(row, seed_number, Path(results), method)


def load_metrics(entry: Entry) -> dict[str, float]:
    """The entry's metrics, read from its results file; a missing method is an error, not a zero."""
    from model.evaluate import method_row

    row = method_row(json.loads(entry.results.read_text()), entry.method, entry.results)
    return {m: float(row[m]) for m in METRICS}


def step_verdict(deltas: list[float]) -> str:
    """The session-23 rule on one step's per-seed differences (this row minus the row before)."""
    if deltas and all(d > 0 for d in deltas):
        return "helps"
    if deltas and all(d < 0 for d in deltas):
        return "hurts"
    return "not resolved"


def collect(entries: list[Entry]) -> dict[str, dict[int, dict[str, float]]]:
    """row -> seed -> metrics, rows in the order of their first entry; a repeated (row, seed) is an error."""
    table: dict[str, dict[int, dict[str, float]]] = {}
    for entry in entries:
        seeds = table.setdefault(entry.row, {})
        if entry.seed in seeds:
            raise ValueError(f"row {entry.row!r} seed {entry.seed} given twice")
        seeds[entry.seed] = load_metrics(entry)
    return table


def steps(table: dict[str, dict[int, dict[str, float]]], metric: str) -> list[dict]:
    """Each step between neighbouring rows, over the seeds both rows have."""
    rows = list(table)
    out = []
    for before, after in pairwise(rows):
        shared = sorted(set(table[before]) & set(table[after]))
        if not shared:
            raise ValueError(f"rows {before!r} and {after!r} share no seed")
        deltas = [table[after][s][metric] - table[before][s][metric] for s in shared]
        out.append({"from": before, "to": after, "seeds": shared, "deltas": deltas,
                    "mean_delta": sum(deltas) / len(deltas), "verdict": step_verdict(deltas)})
    return out


def format_report(table: dict[str, dict[int, dict[str, float]]], step_list: list[dict], metric: str) -> str:
    seeds = sorted({s for row in table.values() for s in row})
    lines = [f"{'row':<28}" + "".join(f"  seed {s} {HEADERS[m]:<6}" for s in seeds for m in METRICS)
             + "".join(f"  mean {HEADERS[m]:<6}" for m in METRICS)]
    for row, by_seed in table.items():
        cells = "".join(f"  {by_seed[s][m]:>13.3f}" if s in by_seed else f"  {'-':>13}"
                        for s in seeds for m in METRICS)
        means = "".join(f"  {sum(v[m] for v in by_seed.values()) / len(by_seed):>11.3f}" for m in METRICS)
        lines.append(f"{row:<28}{cells}{means}")
    lines.append("")
    lines.append(f"steps on {HEADERS[metric]} (this row minus the row before, per seed):")
    for step in step_list:
        deltas = ", ".join(f"{d:+.3f}" for d in step["deltas"])
        lines.append(f"  {step['from']} -> {step['to']}: {deltas} (mean {step['mean_delta']:+.3f}): "
                     f"{step['verdict']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--entry", type=parse_entry, action="append", required=True,
                    help="ROW|SEED|RESULTS_JSON|METHOD (repeat)")
    ap.add_argument("--metric", choices=METRICS, default="recall_at_1", help="the metric the rule reads")
    ap.add_argument("--json", type=Path, help="also write the table and the steps here")
    args = ap.parse_args(argv)
    table = collect(args.entry)
    step_list = steps(table, args.metric)
    print(format_report(table, step_list, args.metric))
    if args.json:
        rows = {row: {str(seed): m for seed, m in by_seed.items()} for row, by_seed in table.items()}
        payload = {"metric": args.metric, "rows": rows, "steps": step_list}
        args.json.write_text(json.dumps(payload, indent=2) + "\n")


if __name__ == "__main__":
    main()
