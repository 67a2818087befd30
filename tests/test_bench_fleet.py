"""The fleet bench's pure helpers (the bench itself starts servers and stays out of the tests)."""

from __future__ import annotations

import pytest

from bench import fleet


def test_summarize_known_values() -> None:
    s = fleet.summarize([10.0, 20.0, 30.0, 40.0, 50.0], elapsed_s=2.0, errors=1, throttled=3)
    assert s["requests"] == 5
    assert s["rps"] == pytest.approx(2.5)
    assert s["p50_ms"] == pytest.approx(30.0)
    assert s["p95_ms"] == pytest.approx(48.0)  # position 0.95 * 4 = 3.8: 40 + 0.8 * (50 - 40)
    assert s["p99_ms"] == pytest.approx(49.6)
    assert s["mean_ms"] == pytest.approx(30.0)
    assert (s["errors"], s["throttled_429"]) == (1, 3)


@pytest.mark.parametrize(("latencies", "elapsed", "match"), [([], 1.0, "no request answered"),
                                                             ([1.0], 0.0, "elapsed_s")])
def test_summarize_rejects_empty_windows(latencies: list[float], elapsed: float, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        fleet.summarize(latencies, elapsed)


def test_schedule_alternates_trees_abba() -> None:
    assert fleet.schedule(["after", "before"], (1, 16), rounds=2) == [
        ("after", 1), ("before", 1), ("before", 16), ("after", 16),
        ("after", 1), ("before", 1), ("before", 16), ("after", 16)]
    assert fleet.schedule(["after"], (1, 16), rounds=1) == [("after", 1), ("after", 16)]


def test_ratios_per_tree_and_between_trees() -> None:
    def w(rps: float, p95: float) -> dict[str, float]:
        return {"rps": rps, "p50_ms": p95 / 2, "p95_ms": p95}

    windows = {"after": {1: [w(4.0, 100.0)], 16: [w(6.0, 3000.0), w(10.0, 1000.0)]},
               "before": {1: [w(2.0, 200.0)], 16: [w(4.0, 4000.0)]}}
    r = fleet.ratios(windows, 16)
    assert r["after_rps_16_over_1"] == pytest.approx(2.0)  # mean of 6 and 10 over 4
    assert r["after_p95_16_over_1"] == pytest.approx(20.0)
    assert r["before_rps_16_over_1"] == pytest.approx(2.0)
    assert r["rps_after_over_before_1"] == pytest.approx(2.0)
    assert r["p95_after_over_before_16"] == pytest.approx(0.5)
