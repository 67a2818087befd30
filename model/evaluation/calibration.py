"""Calibrating the loop-closure threshold (``accept_min_overlap``) on validation worlds.

Every query of every given sequence is answered by the recogniser (a profile, the shipped checkpoint's
descriptors) against the frames more than ``exclude_path_m`` of path before it; its proposed closure is
the verified hit of highest accept score (model/evaluation/closures.py). Pooled over the sequences, the
sweep gives precision and recall per threshold; the chosen threshold is the lowest of the grid that accepts
no false closure, plus ``margin`` (a closure that bends a map costs more than one that is missed, and the
validation worlds are few). Never run this on test data (os0_loop, the unseen worlds).

    PYTHONPATH=$PWD python -m bench.calibrate_accept --split /tmp/val_world  (bench/calibrate_accept.py)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from model.evaluation.closures import (
    CLOSURE_RADIUS_M,
    ClosureCase,
    cases_from_proposals,
    threshold_sweep,
    verified_proposals,
)
from model.evaluation.protocol import EvalConfig, database_of, path_lengths
from model.scan_cache import CachedSequence

THRESHOLDS: np.ndarray = np.round(np.arange(0.05, 1.0001, 0.025), 3)
MARGIN: float = 0.05
DEPTH: int = 10  # hits asked per query (as a SLAM front-end's k); the best verify_top are verified


def sequence_cases(seq: CachedSequence, config: EvalConfig, checkpoint: Path, profile: str = "default",
                   overrides: dict[str, Any] | None = None, radius_m: float = CLOSURE_RADIUS_M,
                   progress: bool = True, query_step: int = 1) -> list[ClosureCase]:
    """One ``ClosureCase`` per query of ``seq`` with a non-empty database (every ``query_step``-th frame
    as a query; every frame stays in the databases)."""
    from tqdm import tqdm

    from model.evaluation.runner import build_scorers

    scorers = build_scorers(seq, config, [("model", checkpoint)], [], progress=progress, profiles=(profile,),
                            overrides=overrides)
    recognizer = scorers[1]
    path = path_lengths(seq.poses)
    queries = []
    for i in tqdm(range(0, len(seq), query_step), desc=f"verify {seq.name}", disable=not progress):
        db = database_of(i, config, path)
        if len(db):
            recognizer.rank(i, db, int(min(len(db), DEPTH)))
            queries.append(i)
    proposals = verified_proposals({q: recognizer.verified.get(q, []) for q in queries})
    return cases_from_proposals(seq, config, proposals, radius_m)


def choose_threshold(sweep: list[dict[str, float]], margin: float = MARGIN) -> float | None:
    """The lowest threshold of ``sweep`` with no false closure at it or any higher threshold, plus
    ``margin`` (capped at 1); None when every threshold accepts a false one."""
    clean = None
    for row in sorted(sweep, key=lambda r: -r["threshold"]):
        if row["false"] > 0:
            break
        clean = row["threshold"]
    return None if clean is None else float(min(1.0, clean + margin))


def format_sweep(sweep: list[dict[str, float]], chosen: float | None) -> str:
    lines = [f"{'threshold':>9s} {'accepted':>8s} {'false':>5s} {'precision':>9s} {'recall':>6s}"]
    lines += [f"{r['threshold']:9.3f} {r['accepted']:8d} {r['false']:5d} {r['precision']:9.3f} "
              f"{r['recall']:6.3f}" for r in sweep]
    lines.append(f"chosen accept_min_overlap: {chosen}" if chosen is not None
                 else "no threshold of the grid reaches precision 1.0")
    return "\n".join(lines)


def calibrate(cases: list[ClosureCase], thresholds: np.ndarray = THRESHOLDS,
              margin: float = MARGIN) -> tuple[list[dict[str, float]], float | None]:
    """The sweep over ``thresholds`` and the chosen threshold (``choose_threshold``)."""
    sweep = threshold_sweep(cases, thresholds)
    return sweep, choose_threshold(sweep, margin)
