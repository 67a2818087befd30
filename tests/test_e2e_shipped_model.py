"""The shipped model through a real service (the demo's drive): revisits must find the right place first.

This is the quality check the mechanics-only e2e tests cannot make: `cctnet demo`'s whole loop (simulated
demo town, a real uvicorn process, the client's localize calls with the default re-ranking) on the shipped
checkpoint, with the correct-first rate of the revisit queries held against a floor well below what was
measured, and far above what the descriptor alone reaches there.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from service.demo import DEFAULT_MODEL_PATH, run_demo

pytestmark = pytest.mark.e2e

# Measured (`cctnet demo`, seed 0, the service's defaults): the shipped model finds the right place first
# (within 5 m) for 267 of 268 revisits, median yaw error 0.22 deg (docs/results/demo.txt). A weaker
# checkpoint of the same architecture found 211 (78.7%) through the same second stage, so 0.85 fails if the
# bundled file regresses that far.
MIN_CORRECT_FIRST = 0.85
MAX_MEDIAN_YAW_ERROR_DEG = 5.0


@pytest.mark.timeout(900)
def test_shipped_model_finds_revisits_first_through_the_service(tmp_path: Path) -> None:
    assert DEFAULT_MODEL_PATH.is_file(), "the shipped checkpoint is missing"
    summary = run_demo(out_dir=tmp_path / "demo", model_path=DEFAULT_MODEL_PATH)
    assert summary["revisits"] >= 200
    assert summary["reranked"] == summary["frames"]
    assert summary["recall_at_1"] >= MIN_CORRECT_FIRST, summary
    assert math.isfinite(summary["yaw_err_median_deg"])
    assert summary["yaw_err_median_deg"] <= MAX_MEDIAN_YAW_ERROR_DEG
