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

# Measured (`cctnet demo`, seed 0, default re-ranking): with the ring-key candidates and the lateral views
# (session 10) the session-6 model found the right place first for 266 of 268 revisits (99.3%), median yaw
# error 0.20 deg; with the lateral views alone 260 (97.0%); by
# alignment + ring key alone it found 249 (92.9%), median yaw error 0.45 deg; the session-5 model
# 241 (89.9%); the session-2 file 211 (78.7%), 193 (72.0%) with the alignment alone, 30 (11%) in
# descriptor order. With the descriptor term (session 11) 263 (98.1%); with the BEV term as well (session
# 12's default) 255 (95.1%, median yaw error 0.20 deg), against 263 without it in the same session; with
# session 13's distinct places and candidates 255 again; with session 15's wider BEV reach 244 (every top hit
# a true match by Over(), 24 of them 5-15 m away); with session 16's nearest agreeing frame first 267.
# 0.85 fails if the shipped file falls back to the session-2 model.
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
