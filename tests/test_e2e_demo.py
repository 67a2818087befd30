"""`cctnet demo` end to end on the simulator's tiny preset with the tiny random-weight model (mechanics)."""

import csv
import math

import pytest

from service.demo import PLOT_NAME, STEPS_NAME, run_demo
from sim.presets import REVISIT_RADIUS
from tests.service_util import make_checkpoint

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def test_demo_runs_and_writes_its_plot(tmp_path, capsys):
    model = make_checkpoint(tmp_path / "tiny.pt")
    summary = run_demo(out_dir=tmp_path / "out", model_path=model, preset="tiny")
    out = capsys.readouterr().out
    assert "recall@1" in out and "latency per localize call" in out
    assert summary["keyframes"] == summary["frames"] > 0
    assert summary["revisits"] > 0 and 0.0 <= summary["recall_at_1"] <= 1.0
    assert math.isfinite(summary["rtt_p50_ms"])
    # the demo's map keeps range images, so every localize call was re-ranked
    assert summary["reranked"] == summary["frames"] and math.isfinite(summary["rerank_p50_ms"])
    assert "re-ranked by range-image alignment" in out
    png = tmp_path / "out" / PLOT_NAME
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the per-scan CSV holds every call, and the summary's recall follows from its rows
    with (tmp_path / "out" / STEPS_NAME).open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == summary["frames"] and [int(r["frame"]) for r in rows] == list(range(len(rows)))
    revisits = [r for r in rows if r["revisit"] == "True"]
    right = [r for r in revisits if float(r["distance_m"]) <= REVISIT_RADIUS]
    assert len(revisits) == summary["revisits"] and len(right) / len(revisits) == summary["recall_at_1"]
