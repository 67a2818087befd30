"""Compare two demo drives scan by scan: which revisits each got right, and what the wrong hits were.

    python scripts/demo_compare.py runs/demo_a runs/demo_b [--names A,B] [--out FILE.json]

Each directory is a ``cctnet demo --out`` directory (its ``demo_steps.csv`` and the simulated town under
``sim_demo_seed*``; both drives must be of the same town). The demo calls a top hit right when it lies
within the simulator's revisit radius (5 m); the eval protocol calls it right when its overlap with the query
(Over(), Eq. 10, delta 1 m) is above 0.3. For each drive this prints both counts, and for the revisits
the two drives disagree on, each drive's hit: its distance, its Over() with the query and its yaw error.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

OVERLAP_TRUE = 0.3
SPEC_NAME = "HDL-64E"


def read_steps(run_dir: Path) -> list[dict]:
    from service.demo import STEPS_NAME

    with (run_dir / STEPS_NAME).open() as f:
        return list(csv.DictReader(f))


def sim_sequence(run_dir: Path) -> Path:
    found = sorted(run_dir.glob("sim_*/sequences/00"))
    if not found:
        raise SystemExit(f"no simulated town under {run_dir}")
    return found[0]


class HitOverlap:
    """Over() of a query and a hit of the demo town, from the simulated scans (memoised range images)."""

    def __init__(self, seq_dir: Path) -> None:
        from model.datasets import KittiSequence
        from model.range_image import get_preset

        self.seq, self.spec, self.images = KittiSequence(seq_dir), get_preset(SPEC_NAME), {}

    def image(self, i: int) -> np.ndarray:
        from model.range_image import range_image

        if i not in self.images:
            self.images[i] = range_image(self.seq[i].points, self.spec)
        return self.images[i]

    def __call__(self, query: int, hit: int) -> float:
        from model.overlap import overlap

        poses = self.seq.poses
        return overlap(self.image(query), self.image(hit), poses[query], poses[hit], self.spec)


def yaw_error(row: dict) -> float:
    from model.metrics import yaw_errors

    return float(yaw_errors(float(row["yaw_deg"]), float(row["yaw_true_deg"])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs=2, type=Path)
    parser.add_argument("--names", default=None, help="two labels, comma-separated [the directory names]")
    parser.add_argument("--radius", type=float, default=None, help="metres [sim.presets.REVISIT_RADIUS]")
    parser.add_argument("--out", type=Path, default=None, help="write the comparison as JSON")
    args = parser.parse_args()
    from sim.presets import REVISIT_RADIUS

    radius = REVISIT_RADIUS if args.radius is None else args.radius
    names = args.names.split(",") if args.names else [p.name for p in args.runs]
    steps = [read_steps(p) for p in args.runs]
    if [len(s) for s in steps] != [len(steps[0])] * 2:
        raise SystemExit("the two drives have different numbers of scans")
    over = HitOverlap(sim_sequence(args.runs[0]))
    revisits = [i for i, row in enumerate(steps[0]) if row["revisit"] == "True"]
    report: dict = {"radius_m": radius, "revisits": len(revisits), "runs": {}, "disagreements": []}
    overlaps_of: dict[str, dict[int, float]] = {}
    for name, rows in zip(names, steps, strict=True):
        hits = [(i, int(rows[i]["hit_frame"])) for i in revisits if rows[i]["hit_frame"]]
        overlaps = overlaps_of[name] = {i: over(i, h) for i, h in hits}
        near = [i for i in revisits if rows[i]["hit_frame"] and float(rows[i]["distance_m"]) <= radius]
        overlapping = [i for i in overlaps if overlaps[i] > OVERLAP_TRUE]
        far_but_true = [i for i in overlapping if i not in near]
        report["runs"][name] = {
            "within_radius": len(near), "overlap_above_0.3": len(overlapping),
            "far_but_overlapping": len(far_but_true),
            "far_but_overlapping_distance_m_median": float(np.median(
                [float(rows[i]["distance_m"]) for i in far_but_true])) if far_but_true else None,
        }
        print(f"{name}: {len(near)}/{len(revisits)} within {radius:g} m, {len(overlapping)} with Over() > "
              f"{OVERLAP_TRUE} ({len(far_but_true)} of them farther than {radius:g} m)")
    print(f"\nrevisits the drives disagree on (within {radius:g} m in one only):")
    print(f"{'frame':>5}  " + "  ".join(f"{n + ': hit, dist, Over(), yaw err':>38}" for n in names))
    for i in revisits:
        right = [bool(r[i]["hit_frame"]) and float(r[i]["distance_m"]) <= radius for r in steps]
        if right[0] == right[1]:
            continue
        cells, entry = [], {"frame": i}
        for name, rows in zip(names, steps, strict=True):
            hit = int(rows[i]["hit_frame"]) if rows[i]["hit_frame"] else None
            o = overlaps_of[name].get(i, float("nan"))
            d = float(rows[i]["distance_m"])
            entry[name] = {"hit": hit, "distance_m": d, "overlap": o, "yaw_error_deg": yaw_error(rows[i])}
            cells.append(f"{hit!s:>5} {d:7.1f} m {o:6.3f} {yaw_error(rows[i]):7.1f} deg")
        report["disagreements"].append(entry)
        print(f"{i:5d}  " + "  ".join(f"{c:>38}" for c in cells))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
