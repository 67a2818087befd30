"""Should a candidate replace the shipped network? The three-part rule of docs/evaluation.md, "Session 29".

    python -m scripts.ship_decision \
        --shipped "v6|results/s29/vc1_desc_v6/00/results.json|results/s29/vc1_service_v6.json" \
        --shipped "v6|results/s29/vc2_desc_v6/00/results.json|results/s29/vc2_service_v6.json" \
        --candidate "A hard|results/s29/vc1_desc_A/00/results.json|results/s29/vc1_service_cand.json" \
        --candidate "A hard|results/s29/vc2_desc_A/00/results.json|results/s29/vc2_service_cand.json"

Each entry is one deciding town: ``METHOD|DESCRIPTOR_RESULTS|SERVICE_SUMMARY``, the method's row of a
``cctnet eval`` results.json (the descriptor order) and a ``scripts.bev_nearest_study --out`` summary (the
service order: its nearest-agreeing row by the overlap criterion). Give the towns in the same order for both.
Means weight every town equally and use the full-precision values. The candidate replaces the shipped
network only if (a) its service-order mean Recall@1% is higher, (b) its service-order mean Recall@1 is not
lower and (c) its descriptor-order mean Recall@1 is higher.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

SERVICE_ORDER_PREFIX = "nearest agreeing"


def town_scores(entry: str) -> dict[str, float]:
    """Descriptor R@1 and service-order R@1 / R@1% of one ``METHOD|RESULTS|SUMMARY`` entry."""
    from model.evaluate import method_row

    method, results, summary = entry.split("|")
    row = method_row(json.loads(Path(results).read_text()), method, results)
    service = [r for r in json.loads(Path(summary).read_text())["rows"]
               if r["criterion"] == "overlap" and r["order"].startswith(SERVICE_ORDER_PREFIX)]
    if len(service) != 1:
        raise SystemExit(f"{summary}: expected one '{SERVICE_ORDER_PREFIX}' overlap row, "
                         f"found {len(service)}")
    return {"descriptor_r1": row["recall_at_1"], "service_r1": service[0]["recall_at_1"],
            "service_r1pct": service[0]["recall_at_1pct"]}


def mean_scores(entries: list[str]) -> dict[str, float]:
    towns = [town_scores(e) for e in entries]
    return {key: sum(t[key] for t in towns) / len(towns) for key in towns[0]}


def decide(shipped: dict[str, float], candidate: dict[str, float]) -> dict[str, bool]:
    """The rule's three conditions and their conjunction."""
    checks = {"a_service_r1pct_higher": candidate["service_r1pct"] > shipped["service_r1pct"],
              "b_service_r1_not_lower": candidate["service_r1"] >= shipped["service_r1"],
              "c_descriptor_r1_higher": candidate["descriptor_r1"] > shipped["descriptor_r1"]}
    return {**checks, "replace": all(checks.values())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shipped", action="append", required=True, help="METHOD|RESULTS|SUMMARY (repeat)")
    ap.add_argument("--candidate", action="append", required=True, help="METHOD|RESULTS|SUMMARY (repeat)")
    args = ap.parse_args()
    if len(args.shipped) != len(args.candidate):
        raise SystemExit("give the same towns for --shipped and --candidate")
    shipped, candidate = mean_scores(args.shipped), mean_scores(args.candidate)
    for label, scores in (("shipped", shipped), ("candidate", candidate)):
        print(f"{label:9s} " + "  ".join(f"{k} {v:.5f}" for k, v in scores.items()))
    verdict = decide(shipped, candidate)
    for key, value in verdict.items():
        print(f"{key}: {value}")


if __name__ == "__main__":
    main()
