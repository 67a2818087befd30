"""Metric functions on hand-built rankings (values worked out by hand in the comments)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.metrics import (
    precision_recall,
    recall_at_n,
    recall_at_percent,
    recall_at_sequence_percent,
    recall_curve,
    relative_yaw_deg,
    top_percent_count,
    wrap_degrees,
    yaw_errors,
)

# Four queries, five ranks: first hits at rank 1, 3, never, 2.
RANKING = np.array([
    [1, 0, 0, 0, 0],
    [0, 0, 1, 0, 1],
    [0, 0, 0, 0, 0],
    [0, 1, 0, 0, 0],
], dtype=bool)


def test_recall_at_n_by_hand() -> None:
    assert recall_at_n(RANKING, 1) == 0.25
    assert recall_at_n(RANKING, 2) == 0.5
    assert recall_at_n(RANKING, 3) == 0.75
    assert recall_at_n(RANKING, 5) == 0.75
    np.testing.assert_array_equal(recall_curve(RANKING, 5), [0.25, 0.5, 0.75, 0.75, 0.75])


def test_recall_errors() -> None:
    with pytest.raises(ValueError, match="n must be"):
        recall_at_n(RANKING, 0)
    with pytest.raises(ValueError, match="only 5 entries"):
        recall_at_n(RANKING, 6)
    assert math.isnan(recall_at_n(np.zeros((0, 3), dtype=bool), 1))


def test_top_percent_count() -> None:
    np.testing.assert_array_equal(top_percent_count(np.array([10, 149, 150, 251, 1000])), [1, 1, 2, 3, 10])


def test_recall_at_percent_uses_each_querys_database() -> None:
    # Database sizes 100, 300, 50, 100 -> N = 1, 3, 1, 1: hits for queries 0 and 1 only.
    assert recall_at_percent(RANKING, np.array([100, 300, 50, 100])) == 0.5
    # With 200 entries query 3 gets N = 2 and counts too.
    assert recall_at_percent(RANKING, np.array([100, 300, 50, 200])) == 0.75
    with pytest.raises(ValueError, match="needs 6"):
        recall_at_percent(RANKING, np.array([100, 600, 50, 100]))
    with pytest.raises(ValueError, match="one database size"):
        recall_at_percent(RANKING, np.array([100, 100]))


def test_recall_at_sequence_percent_gives_every_query_one_n() -> None:
    # 100 frames -> N = 1 for all: only query 0. 200 -> N = 2: queries 0 and 3. 300 -> N = 3: 0, 1, 3.
    assert recall_at_sequence_percent(RANKING, 100) == 0.25
    assert recall_at_sequence_percent(RANKING, 200) == 0.5
    assert recall_at_sequence_percent(RANKING, 300) == 0.75
    # N is rounded, not a ceiling: 249 frames -> 2 (OverlapTransformer's script scores top 45 for 4,541).
    assert recall_at_sequence_percent(RANKING, 249) == 0.5
    # The per-query version with databases that sum up to the same 300-frame sequence counts fewer:
    # query 3's database of 100 gives it one slot, so its rank-2 hit is missed.
    assert recall_at_percent(RANKING, np.array([100, 300, 50, 100])) == 0.5
    with pytest.raises(ValueError, match="only 5 entries"):
        recall_at_sequence_percent(RANKING, 600)
    with pytest.raises(ValueError, match="sequence_length"):
        recall_at_sequence_percent(RANKING, 0)


def test_precision_recall_by_hand() -> None:
    # Five queries; query 4 has no true match. Sorted by score: c(0.9) w(0.8) c(0.7) w(0.6, no match) c(0.5)
    score = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    correct = np.array([True, False, True, False, True])
    has = np.array([True, True, True, False, True])
    pr = precision_recall(score, correct, has)
    np.testing.assert_allclose(pr.precision, [1, 1 / 2, 2 / 3, 2 / 4, 3 / 5])
    np.testing.assert_allclose(pr.recall, [1 / 4, 1 / 4, 2 / 4, 2 / 4, 3 / 4])
    # F1 = 0.4, 0.333, 0.571, 0.5, 0.667 -> best at the last threshold.
    assert pr.f1_max == pytest.approx(2 * 0.6 * 0.75 / 1.35)
    assert pr.f1_threshold == 0.5


def test_precision_recall_ties_enter_together() -> None:
    pr = precision_recall(np.array([0.5, 0.5]), np.array([True, False]), np.array([True, True]))
    np.testing.assert_allclose(pr.precision, [0.5])
    np.testing.assert_allclose(pr.recall, [0.5])


def test_precision_recall_rejects_impossible_input() -> None:
    with pytest.raises(ValueError, match="cannot be correct"):
        precision_recall(np.array([0.5]), np.array([True]), np.array([False]))
    with pytest.raises(ValueError, match="one length"):
        precision_recall(np.array([0.5, 0.4]), np.array([True]), np.array([True]))
    assert precision_recall(np.array([0.5]), np.array([False]), np.array([False])).f1_max == 0.0


def test_wrap_and_yaw_errors() -> None:
    wrapped = wrap_degrees(np.array([0, 180, -180, 190, -190, 540]))
    np.testing.assert_allclose(wrapped, [0, 180, 180, -170, 170, 180])
    np.testing.assert_allclose(yaw_errors(np.array([179.0, 10.0]), np.array([-179.0, 350.0])), [2.0, 20.0])


def _pose(yaw_deg: float, x: float = 0.0) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    mat = np.eye(4)
    mat[:2, :2] = [[c, -s], [s, c]]
    mat[0, 3] = x
    return mat


def test_relative_yaw_sign_convention() -> None:
    # Sensor turned by +30 deg: the world (and so the reference cloud) appears turned by -30 deg.
    assert relative_yaw_deg(_pose(30.0), _pose(0.0)) == pytest.approx(-30.0)
    assert relative_yaw_deg(_pose(-100.0, 5.0), _pose(100.0)) == pytest.approx(-160.0)
    stack = relative_yaw_deg(np.stack([_pose(10.0), _pose(0.0)]), np.stack([_pose(0.0), _pose(10.0)]))
    np.testing.assert_allclose(stack, [-10.0, 10.0])
