"""Geometric verification (model/recognition/verification.py) and the loop-closure metrics
(model/evaluation/closures.py, calibration.py)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from model.evaluation.calibration import calibrate, choose_threshold
from model.evaluation.closures import (
    ClosureCase,
    cases_from_proposals,
    closure_result,
    pose_errors,
    verified_proposals,
)
from model.evaluation.protocol import EvalConfig
from model.range_image import get_preset, range_image
from model.recognition import RecognizerConfig
from model.recognition.interfaces import Match
from model.recognition.memory import MemorySource
from model.recognition.verification import Verifier, information_of, initial_guess
from tests.scenes import rotate_z, scene_points

SPEC = get_preset("HDL-64E")


def _image(points: np.ndarray) -> np.ndarray:
    return range_image(np.c_[points, np.zeros(len(points))].astype(np.float32), SPEC)


def _yaw_matrix(deg: float, t: tuple[float, float, float]) -> np.ndarray:
    a = math.radians(deg)
    m = np.eye(4)
    m[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    m[:3, 3] = t
    return m


@pytest.fixture(scope="module")
def yard():
    """The yard's scan as keyframe 0, and the same yard seen from a sensor at a known pose in its frame."""
    points = scene_points(SPEC)
    true = _yaw_matrix(12.0, (1.3, -0.7, 0.05))  # keyframe_T_query
    query_points = rotate_z(points - true[:3, 3], -12.0)
    keyframe = _image(points)
    source = MemorySource(np.stack([keyframe]), np.eye(4)[None], SPEC)
    return _image(query_points), source, true


def _verify(query_image, source, match, config=None):
    (verified,) = Verifier(config or RecognizerConfig())(query_image, SPEC, [match], source)
    return verified.verification


def test_registration_recovers_a_known_rigid_transform(yard):
    query_image, source, true = yard
    # the re-scoring's coarse estimate: yaw 3 deg off (hits' convention: minus the pose's yaw), offset 1.2 m
    # off (a BEV cell's worth)
    v = _verify(query_image, source, Match(0, 0.9, 0.9, -9.0, 0.5, 0.5, (0.4, 0.2), -10.0))
    assert v is not None and v.converged
    t_err, r_err = pose_errors(v.pose, true)
    assert t_err < 0.1 and r_err < 0.5
    assert abs(v.yaw_deg - 12.0) < 0.5
    assert np.allclose(v.position, v.pose[:3, 3])
    q = np.array(v.quaternion_xyzw)
    assert q[3] == pytest.approx(math.cos(math.radians(v.yaw_deg) / 2), abs=0.01)
    assert v.overlap > 0.9 and v.accepted
    assert 0 < v.fitness_rmse_m < RecognizerConfig().verify_inlier_m


def test_information_matrix_is_symmetric_positive_semidefinite(yard):
    query_image, source, _ = yard
    v = _verify(query_image, source, Match(0, 0.9, 0.9, -12.0, 0.5, 0.5, (1.3, -0.7), -12.0))
    info = v.information
    assert info.shape == (6, 6) and np.array_equal(info, info.T)
    eig = np.linalg.eigvalsh(info)
    assert eig.min() >= -1e-9 * eig.max() and eig.max() > 0
    # translation first: a registration constrains x, y on the yard's walls
    assert info[0, 0] > 0 and info[1, 1] > 0


def test_a_keyframe_registered_beyond_the_offset_limit_is_not_a_closure(yard):
    """A loop closure is a revisit: the same registration (1.48 m planar offset) is accepted under a 2 m
    limit and not under a 1 m one, where its accept score is 0 and its pose and overlap stay as they are."""
    query_image, source, true = yard
    match = Match(0, 0.9, 0.9, -12.0, 0.5, 0.5, (1.3, -0.7), -12.0)
    near = _verify(query_image, source, match, RecognizerConfig(accept_max_offset_m=2.0))
    far = _verify(query_image, source, match, RecognizerConfig(accept_max_offset_m=1.0))
    assert near.accepted and near.accept_score == near.overlap > 0.9
    assert not far.accepted and far.accept_score == 0.0
    np.testing.assert_array_equal(far.pose, near.pose)
    assert far.overlap == near.overlap and pose_errors(far.pose, true)[0] < 0.1


def test_information_of_reorders_rotation_translation():
    h = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # small_gicp: rx ry rz tx ty tz
    h[0, 3] = h[3, 0] = 0.5
    out = information_of(h)
    assert np.diag(out).tolist() == [4.0, 5.0, 6.0, 1.0, 2.0, 3.0]
    assert out[3, 0] == out[0, 3] == 0.5


def test_a_wrong_place_is_not_accepted(yard):
    query_image, _, _ = yard
    # another place: an open street of two long parallel walls 6 m either side and a few poles
    rng = np.random.default_rng(3)
    az = rng.uniform(-math.pi, math.pi, 60000)
    el = np.radians(rng.uniform(-24.0, 2.0, 60000))
    with np.errstate(divide="ignore"):
        t_wall = np.where(np.abs(np.sin(az)) > 1e-6, 6.0 / np.abs(np.sin(az)), np.inf)
    t_ground = np.where(el < 0, 1.7 / np.tan(-el), np.inf)
    horizontal = np.minimum(np.minimum(t_wall, t_ground), 70.0)
    street = np.stack([horizontal * np.cos(az), horizontal * np.sin(az),
                       np.clip(horizontal * np.tan(el), -1.7, None)], axis=1)
    source = MemorySource(np.stack([_image(street)]), np.eye(4)[None], SPEC)
    v = _verify(query_image, source, Match(0, 0.9, 0.9, 0.0, 0.5, 0.5, (0.0, 0.0), 0.0))
    assert v is not None and not v.accepted
    assert v.accept_score < RecognizerConfig().accept_min_overlap


def test_unverified_beyond_verify_top_and_without_images(yard):
    query_image, source, _ = yard
    matches = [Match(0, 0.9, 0.9, -12.0, 0.5, 0.5, (1.3, -0.7), -12.0)] * 3
    out = Verifier(RecognizerConfig(verify_top=2))(query_image, SPEC, matches, source)
    assert [m.verification is not None for m in out] == [True, True, False]

    class NoImages:
        def range_images(self, ids):
            return {kid: None for kid in ids}

    out = Verifier(RecognizerConfig())(query_image, SPEC, matches[:1], NoImages())
    assert out[0].verification is None


def test_initial_guess_follows_the_hits_yaw_convention():
    guess = initial_guess(Match(0, 0.5, 0.5, 30.0, 0.1, 0.5, (2.0, -1.0), 30.0))
    assert math.degrees(math.atan2(guess[1, 0], guess[0, 0])) == pytest.approx(-30.0)
    assert guess[:3, 3].tolist() == [2.0, -1.0, 0.0]
    assert np.array_equal(initial_guess(Match(0, 0.5, 0.5, float("nan"), 0.1)), np.eye(4))


# ---------------------------------------------------------------------------------------------- metrics
def _line_sequence(n: int = 12, step: float = 10.0):
    """Frames along x, 10 m apart, then back: frame n + i stands 1 m beside frame n - 1 - i."""
    xs = [i * step for i in range(n)] + [(n - 1 - i) * step for i in range(n)]
    poses = np.stack([_yaw_matrix(0.0, (x, 1.0 if i >= n else 0.0, 0.0)) for i, x in enumerate(xs)])
    return SimpleNamespace(poses=poses, spec=SPEC, name="line")


def test_closure_metrics_on_a_hand_built_case():
    seq = _line_sequence()
    config = EvalConfig(exclusion=0, criterion="distance")
    # queries 12..15 revisit frames 11..8 (1 m away); queries 3, 4 have no revisit (their databases are
    # the frames before them, all >= 10 m away)
    true = {q: np.linalg.solve(seq.poses[23 - q], seq.poses[q]) for q in range(12, 16)}
    off = _yaw_matrix(1.0, (0.1, 0.0, 0.0))  # 0.1 m and 1 deg off
    proposals = {12: (11, 0.9, true[12]), 13: (10, 0.8, true[13] @ off), 14: (3, 0.7, None),  # wrong place
                 15: (8, 0.3, true[15]), 3: (0, 0.75, None), 4: (-1, float("-inf"), None)}
    cases = cases_from_proposals(seq, config, proposals, radius_m=8.0)
    by_query = {c.query: c for c in cases}
    assert [by_query[q].true for q in (12, 13, 14, 15, 3, 4)] == [True, True, False, True, False, False]
    assert [by_query[q].has_revisit for q in (12, 13, 14, 15, 3, 4)] == [True] * 4 + [False] * 2

    result = closure_result("m", seq, config, cases, threshold=0.6, radius_m=8.0)
    assert result.revisit_queries == 4 and result.queries == 6
    # at 0.8 and above two true, no false: recall 0.5 at precision 1; below it 0.75 (query 3) is false
    assert result.recall_at_100p == pytest.approx(0.5) and result.threshold_at_100p == pytest.approx(0.8)
    # F1 at 0.3: 3 true of 5 accepted, recall 0.75 -> 2 * 0.6 * 0.75 / 1.35
    assert result.f1_max == pytest.approx(max(2 * 0.6 * 0.75 / 1.35, 2 * 1.0 * 0.5 / 1.5))
    assert (result.accepted, result.false_accepted, result.false_loops_without_revisit) == (4, 2, 1)
    assert result.recall_at_threshold == pytest.approx(0.5)
    # the true accepted closures with a pose: 12 (exact) and 13 (0.1 m, 1 deg)
    assert sorted((q, round(t, 6), round(r, 6)) for q, _, t, r in result.errors) == [
        (12, 0.0, 0.0), (13, 0.1, 1.0)]
    assert result.translation_error_median_m == pytest.approx(0.05)
    assert result.rotation_error_median_deg == pytest.approx(0.5)

    sweep, chosen = calibrate(cases, thresholds=np.array([0.5, 0.7, 0.76, 0.85, 0.95]), margin=0.05)
    assert [r["false"] for r in sweep] == [2, 2, 0, 0, 0]
    assert chosen == pytest.approx(0.81)
    assert choose_threshold([{"threshold": 0.5, "false": 1}]) is None


def test_verified_proposals_take_the_best_accept_score():
    def hit(kid, score):
        v = SimpleNamespace(accept_score=score, pose=np.eye(4) * kid)
        return SimpleNamespace(keyframe_id=kid, verification=v)

    out = verified_proposals({0: [hit(1, 0.2), hit(2, 0.6), hit(3, 0.0)], 1: [hit(4, 0.0)], 2: []})
    assert out[0][:2] == (2, 0.6)
    assert out[1] == (-1, float("-inf"), None) and out[2] == (-1, float("-inf"), None)


def test_closure_case_is_a_value():
    c = ClosureCase(1, 2, 0.5, None, True, True)
    assert c == ClosureCase(1, 2, 0.5, None, True, True)
