"""Range-image alignment re-ranking (model/rerank.py) and its evaluation scorer (model/evaluate.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.evaluate import RERANK_OFFSET, EvalConfig, NetworkScorer, RerankScorer
from model.range_image import PRESETS, project
from model.rerank import align, alignment_input, rerank_order
from model.scan_cache import CachedSequence
from tests.distinct_spec import greedy_distinct
from tests.scenes import rotate_z, scene_points

SPEC = PRESETS["VLP-16"]  # 16 x 900: 0.4 deg per column


def _angle_error(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.mark.parametrize("angle", [0.0, 33.2, 180.0, -97.6])
def test_rotated_scan_aligns_with_its_yaw_and_beats_translated_scans(angle: float) -> None:
    points = scene_points(SPEC)
    reference = project(points, SPEC).range
    query = project(rotate_z(points, angle), SPEC).range
    # the same scene seen from 3, 8 and 15 m away: the scan itself (rotated) must align best
    shifted = [project(points - np.array([d, 0.0, 0.0]), SPEC).range for d in (3.0, 8.0, 15.0)]
    yaw, score = align(query, np.stack([*shifted, reference]))
    assert rerank_order(score)[0] == 3
    assert _angle_error(yaw[3], angle) < 1.0  # within ~2 columns
    assert score[3] > 0.9


@pytest.mark.parametrize(("shift", "row_pool", "column_pool"), [(25, 1, 1), (24, 4, 2), (30, 3, 2)])
def test_whole_column_shifts_are_exact(shift: int, row_pool: int, column_pool: int) -> None:
    image = np.random.default_rng(shift).uniform(1.0, 60.0, size=SPEC.shape).astype(np.float32)
    image[:, ::7] = -1.0  # empty pixels
    yaw, score = align(np.roll(image, -shift, axis=1), image[None], row_pool, column_pool)
    assert yaw[0] == pytest.approx(shift * 0.4, abs=1e-9)
    assert score[0] == pytest.approx(1.0)


def test_pooling_averages_blocks_and_keeps_whole_shifts() -> None:
    image = np.arange(4 * 6, dtype=np.float32).reshape(4, 6) + 1.0
    pooled = alignment_input(image, row_pool=2, column_pool=3)
    assert pooled.tolist() == [[(1 + 2 + 3 + 7 + 8 + 9) / 6, (4 + 5 + 6 + 10 + 11 + 12) / 6],
                               [(13 + 14 + 15 + 19 + 20 + 21) / 6, (16 + 17 + 18 + 22 + 23 + 24) / 6]]
    # 4 does not divide 6: no column pooling (a shift must stay whole); the 4th row is dropped
    assert alignment_input(image, row_pool=3, column_pool=4).shape == (1, 6)


def test_empty_pixels_count_as_zero_and_shapes_are_checked() -> None:
    image = np.array([[-1.0, 2.5, 0.0, 7.0]], dtype=np.float32)
    assert alignment_input(image).tolist() == [[0.0, 2.5, 0.0, 7.0]]
    assert align(np.ones((4, 8)), np.ones((0, 4, 8)))[0].shape == (0,)
    with pytest.raises(ValueError, match="candidates"):
        align(np.ones((4, 8)), np.ones((2, 4, 9)))
    with pytest.raises(ValueError, match="query"):
        align(np.ones(8), np.ones((2, 4, 8)))


def test_rerank_order_is_stable_on_ties() -> None:
    assert rerank_order(np.array([0.2, 0.9, 0.2, 0.9])).tolist() == [1, 3, 0, 2]


class FixedEncoder:
    """A model stand-in whose descriptors are given per frame (the encoder is not what is under test)."""

    class config:  # noqa: N801 - mimics LoadedModel.config
        descriptor_dim = 2

    name = "fixed"

    def __init__(self, descriptors: np.ndarray) -> None:
        self.descriptors = descriptors
        self.calls = 0

    def encode(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = self.descriptors[self.calls:self.calls + len(images)]
        self.calls += len(images)
        return out, np.zeros((len(images), 1, images.shape[-1]), dtype=np.float32)


def test_rerank_scorer_reorders_only_the_best_candidates() -> None:
    rng = np.random.default_rng(3)
    images = rng.uniform(1.0, 60.0, size=(6, *SPEC.shape)).astype(np.float32)
    images[5] = np.roll(images[1], 40, axis=1)  # the query (frame 5) is frame 1 turned
    # descriptors: frames 2 and 3 look most like the query, frame 1 third, frames 0 and 4 last
    angles = np.radians([80.0, 20.0, 5.0, 10.0, 90.0, 0.0])
    descriptors = np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)
    seq = CachedSequence("toy", images.astype(np.float16), np.stack([np.eye(4)] * 6), SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    database = np.arange(5)
    plain = base.scores(5, database)
    assert np.argsort(-plain)[:3].tolist() == [2, 3, 1]
    scorer = RerankScorer(base, candidates=3)
    scores = scorer.scores(5, database)
    assert int(np.argmax(scores)) == 1  # alignment finds the turned scan among the 3 candidates
    assert (scores[[1, 2, 3]] >= RERANK_OFFSET - 1.0).all()
    assert scores[[0, 4]].tolist() == plain[[0, 4]].tolist()  # the rest keep their descriptor score
    assert _angle_error(scorer.yaw_many(np.array([[5, 1]]))[0], -40 * 0.4) < 1e-6
    with pytest.raises(ValueError, match="candidates"):
        RerankScorer(base, candidates=0)


def test_fused_score_subtracts_the_scaled_ring_key_distance() -> None:
    from model.rerank import fused_score

    got = fused_score(np.array([0.9, 0.8]), np.array([2.0, 0.0]), weight=0.5, scale=1.0)
    np.testing.assert_allclose(got, [-0.1, 0.8])
    assert rerank_order(got).tolist() == [1, 0]  # a far better ring key overturns a small alignment lead


def test_ring_key_rerank_scorer_uses_the_ring_keys_of_the_same_frames() -> None:
    from model.baselines.scan_context import ScanContext
    from model.rerank import fused_score

    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(5)]
                      + [project(rotate_z(scene_points(SPEC, seed=1), 30.0), SPEC).range])
    descriptors = np.tile(np.array([[1.0, 0.0]], dtype=np.float32), (6, 1))
    seq = CachedSequence("toy", images.astype(np.float16), np.stack([np.eye(4)] * 6), SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    scorer = RerankScorer(base, candidates=5, ring_key=True)
    assert "ring key" in scorer.name
    database = np.arange(5)
    scores = scorer.scores(5, database)
    keys = ScanContext(SPEC).ring_keys(np.asarray(seq.ranges, dtype=np.float32))
    _, alignment = align(np.asarray(seq.ranges[5]), np.asarray(seq.ranges[database]))
    expected = fused_score(alignment, np.linalg.norm(keys[database] - keys[5], axis=1))
    np.testing.assert_allclose(scores, RERANK_OFFSET + expected, atol=1e-9)
    assert int(np.argmax(scores)) == 1  # the same scene turned by 30 deg


def test_descriptor_term_adds_the_weighted_similarity_to_the_fused_score() -> None:
    from model.baselines.scan_context import ScanContext
    from model.rerank import fused_score, with_descriptor

    np.testing.assert_allclose(with_descriptor(np.array([0.5, 0.6]), np.array([0.9, 0.2]), 0.3), [0.77, 0.66])
    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(5)]
                      + [project(rotate_z(scene_points(SPEC, seed=1), 30.0), SPEC).range])
    angles = np.radians([0.0, 120.0, 60.0, 90.0, 100.0, 0.0])  # frame 1 (the same scene): far from alike
    descriptors = np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)
    seq = CachedSequence("toy", images.astype(np.float16), np.stack([np.eye(4)] * 6), SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    database = np.arange(5)
    keys = ScanContext(SPEC).ring_keys(np.asarray(seq.ranges, dtype=np.float32))
    _, alignment = align(np.asarray(seq.ranges[5]), np.asarray(seq.ranges[database]))
    fused = fused_score(alignment, np.linalg.norm(keys[database] - keys[5], axis=1))
    similarity = base.scores(5, database)
    for weight in (0.3, 5.0):
        scorer = RerankScorer(base, candidates=5, ring_key=True, descriptor_weight=weight)
        assert scorer.name == f"fixed + align+ring key+descriptor {weight:g}@5"
        scores = scorer.scores(5, database)
        np.testing.assert_allclose(scores, RERANK_OFFSET + fused + weight * similarity, atol=1e-9)
    light = RerankScorer(base, 5, ring_key=True, descriptor_weight=0.3)
    assert int(np.argmax(light.scores(5, database))) == 1  # a small weight keeps the aligned scene first
    assert int(np.argmax(scores)) == 0  # at weight 5 the descriptor's best overturns the alignment
    with pytest.raises(ValueError, match="descriptor_weight"):
        RerankScorer(base, candidates=5, descriptor_weight=-0.1)


def test_ring_key_scorer_rolls_only_the_queries_under_rotate_queries() -> None:
    from types import SimpleNamespace

    from model.baselines.scan_context import ScanContext
    from model.evaluate import query_shifts

    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(4)])
    seq = CachedSequence("toy", images.astype(np.float16), np.stack([np.eye(4)] * 4), SPEC)
    config = EvalConfig(exclusion=0, rotate_queries=True, seed=1)
    shifts = query_shifts(seq, config)
    # only what RerankScorer reads from its base: the ring keys do not depend on the descriptors
    base = SimpleNamespace(name="toy", seq=seq, shifts=shifts, encode_ms=0.0)
    scorer = RerankScorer(base, candidates=3, ring_key=True)
    method = ScanContext(SPEC)
    stored = np.asarray(seq.ranges, dtype=np.float32)
    assert shifts is not None and (shifts % (SPEC.width // method.sectors) != 0).any()
    rolled = np.stack([np.roll(img, int(s), axis=1) for img, s in zip(stored, shifts, strict=True)])
    np.testing.assert_allclose(scorer.ring_keys, method.ring_keys(stored))
    np.testing.assert_allclose(scorer.query_ring_keys, method.ring_keys(rolled))


def test_fill_holes_takes_the_closest_neighbour_and_leaves_wide_gaps() -> None:
    from model.rerank import fill_holes

    image = np.array([[5.0, -1.0, 9.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 4.0],
                      [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0]], dtype=np.float32)
    filled = fill_holes(image, passes=1)
    # row 0: the gap between 5 and 9 takes 5; next to 9 takes 9; column 8 takes 4 and column 0's left
    # neighbour wraps round to column 9; row 1 takes the pixel above it
    assert filled[0].tolist() == [5.0, 5.0, 9.0, 9.0, -1.0, -1.0, -1.0, -1.0, 4.0, 4.0]
    assert filled[1].tolist() == [5.0, -1.0, 9.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 4.0]
    assert fill_holes(image, passes=0).tolist() == image.tolist()
    assert (fill_holes(image, passes=2)[0, 4:8] == [9.0, -1.0, -1.0, 4.0]).all()


def test_lateral_view_matches_the_scan_taken_from_the_moved_position() -> None:
    from model.rerank import lateral_views

    points = scene_points(SPEC)
    image = project(points, SPEC).range
    views = lateral_views(image, SPEC, (0.0, 2.0))
    assert np.array_equal(views[0], image)
    truth = project(points - np.array([0.0, 2.0, 0.0]), SPEC).range
    both = (views[1] > 0) & (truth > 0)
    assert both.mean() > 0.5
    assert np.median(np.abs(views[1][both] - truth[both])) < 0.2  # metres; pixel-centre reprojection
    assert np.median(np.abs(image[both] - truth[both])) > 0.5  # while the unmoved scan is off


def test_align_lateral_finds_a_reverse_pass_from_the_other_lane() -> None:
    from model.rerank import align_lateral

    points = scene_points(SPEC)
    query = project(points, SPEC).range
    # the candidate's sensor stood 3 m to the query's left, turned by a half turn
    candidate = project(rotate_z(points - np.array([0.0, 3.0, 0.0]), 180.0), SPEC).range[None]
    yaw0, score0 = align(query, candidate)
    yaw, score, offset = align_lateral(query, candidate, SPEC, (0.0, -3.0, 3.0), penalty_per_m=0.0)
    assert offset[0] == 3.0
    assert _angle_error(yaw[0], 180.0) < 1.0
    assert score[0] > score0[0] + 0.05
    # with only the unmoved view it is exactly ``align``
    same = align_lateral(query, candidate, SPEC, (0.0,), penalty_per_m=0.0)
    assert same[0][0] == yaw0[0] and same[1][0] == score0[0] and same[2][0] == 0.0
    # a penalty larger than the gain keeps the unmoved view
    assert align_lateral(query, candidate, SPEC, (0.0, 3.0), penalty_per_m=1.0)[2][0] == 0.0
    for bad in ((), (3.0,), (0.0, 3.0, 3.0), (0.0, float("nan"))):
        with pytest.raises(ValueError, match="lateral offsets"):
            align_lateral(query, candidate, SPEC, bad, penalty_per_m=0.0)


def test_lateral_offsets_parse_from_a_comma_list() -> None:
    from model.rerank import parse_lateral_offsets

    assert parse_lateral_offsets("0, -3.6,3.6") == (0.0, -3.6, 3.6)
    for bad in ("", "3.6", "0,x", "0,0"):
        with pytest.raises(ValueError, match="lateral offsets"):
            parse_lateral_offsets(bad)


def test_lateral_rerank_scorer_takes_the_best_view_less_the_penalty() -> None:
    from model.rerank import align_lateral

    points = scene_points(SPEC, seed=2)
    others = [project(scene_points(SPEC, seed=s), SPEC).range for s in (3, 4)]
    reverse = project(rotate_z(points - np.array([0.0, 3.0, 0.0]), 180.0), SPEC).range
    images = np.stack([*others, reverse, project(points, SPEC).range])  # frame 3 is the query
    descriptors = np.tile(np.array([[1.0, 0.0]], dtype=np.float32), (4, 1))
    seq = CachedSequence("toy", images.astype(np.float16), np.stack([np.eye(4)] * 4), SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    offsets, penalty = (0.0, -3.0, 3.0), 0.01
    scorer = RerankScorer(base, candidates=3, lateral_offsets_m=offsets, lateral_penalty=penalty)
    assert scorer.name == "fixed + align+lateral@3"
    database = np.arange(3)
    scores = scorer.scores(3, database)
    _, peak, offset = align_lateral(np.asarray(seq.ranges[3]), np.asarray(seq.ranges[database]), SPEC,
                                    offsets, penalty)
    np.testing.assert_allclose(scores, RERANK_OFFSET + peak - penalty * np.abs(offset), atol=1e-9)
    assert offset[2] == 3.0 and int(np.argmax(scores)) == 2
    assert _angle_error(scorer.yaw_many(np.array([[3, 2]]))[0], 180.0) < 1.0
    # many pairs, queries interleaved: each yaw is that pair's own, in the pairs' order
    pairs = np.array([[3, 2], [2, 3], [3, 0], [2, 1], [3, 1]])
    one_by_one = [scorer.yaw_many(pair[None])[0] for pair in pairs]
    np.testing.assert_allclose(scorer.yaw_many(pairs), one_by_one, atol=1e-9)
    assert scorer.yaw_many(np.zeros((0, 2), dtype=np.int64)).shape == (0,)


def test_ring_key_candidates_bring_in_a_frame_the_descriptor_ranks_low() -> None:
    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in (3, 4, 5)]
                      + [project(rotate_z(scene_points(SPEC, seed=5), 30.0), SPEC).range])  # query = 2 turned
    angles = np.radians([10.0, 20.0, 80.0, 0.0])  # by descriptor frame 2 comes last
    descriptors = np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)
    seq = CachedSequence("toy", images.astype(np.float16), np.stack([np.eye(4)] * 4), SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    database = np.arange(3)
    plain = RerankScorer(base, candidates=1)
    assert int(np.argmax(plain.scores(3, database))) == 0  # only the descriptor's best is aligned
    widened = RerankScorer(base, candidates=1, ring_key_candidates=1)
    assert widened.name == "fixed + align@1+1 by ring key"
    scores = widened.scores(3, database)
    assert int(np.argmax(scores)) == 2  # the same scene, nearest by ring key, aligned and ranked first
    assert (scores[[0, 2]] >= RERANK_OFFSET - 1.0).all() and scores[1] < RERANK_OFFSET - 1.0
    descriptor = base.scores(3, database)
    assert widened.candidate_positions(3, database, descriptor).tolist() == [0, 2]
    assert plain.candidate_positions(3, database, descriptor).tolist() == [0]
    with pytest.raises(ValueError, match="ring_key_candidates"):
        RerankScorer(base, candidates=1, ring_key_candidates=-1)


def test_distinct_places_puts_one_hit_per_place_first_and_drops_nothing() -> None:
    from model.rerank import distinct_kept, distinct_places

    # hits best first: two frames of street A (0, 1 m), street B (30 m), A again (2 m), B (31 m), C (80 m)
    xs = [0.0, 1.0, 30.0, 2.0, 31.0, 80.0]
    positions = np.array([[x, 5.0, 0.2] for x in xs])
    order = distinct_places(positions, 5.0)
    assert order.tolist() == [0, 2, 5, 1, 3, 4] == greedy_distinct(xs, 5.0)
    assert distinct_kept(positions, 5.0).tolist() == [True, False, True, False, False, True]
    # a hit exactly at the separation is suppressed; one just beyond it is kept
    assert distinct_places(np.array([[0.0, 0.0], [5.0, 0.0], [5.001, 0.0]]), 5.0).tolist() == [0, 2, 1]
    # only kept hits suppress: at 1.5 m, the hit at 1 m is suppressed by the one at 0 m, and the hit at 1.8 m
    # is kept (1.8 m from the kept one) although it lies 0.8 m from the suppressed one
    assert distinct_places(np.array([[0.0, 0.0], [1.0, 0.0], [1.8, 0.0]]), 1.5).tolist() == [0, 2, 1]
    assert distinct_places(positions, 0.0).tolist() == list(range(6))  # 0 = off
    assert distinct_places(positions[:1], 5.0).tolist() == [0]
    assert distinct_places(np.zeros((0, 3)), 5.0).tolist() == []
    rng = np.random.default_rng(3)
    for _ in range(20):
        xs = rng.uniform(0, 60, size=int(rng.integers(2, 30))).tolist()
        r = float(rng.uniform(0.5, 20))
        order = distinct_places(np.array([[x, 0.0] for x in xs]), r)
        assert order.tolist() == greedy_distinct(xs, r)
        assert sorted(order.tolist()) == list(range(len(xs))) and order[0] == 0


def test_distinct_places_keeps_hits_of_unknown_position() -> None:
    from model.rerank import distinct_places

    positions = np.array([[0.0, 0.0], [np.nan, np.nan], [1.0, 0.0], [40.0, 0.0]])
    assert distinct_places(positions, 5.0).tolist() == [0, 1, 3, 2]


def test_rerank_scorer_with_place_separation_lists_distinct_places_first() -> None:
    from model.evaluate import DISTINCT_OFFSET, separated_scores

    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(6)]
                      + [project(rotate_z(scene_points(SPEC, seed=1), 30.0), SPEC).range])
    descriptors = np.tile(np.array([[1.0, 0.0]], dtype=np.float32), (7, 1))
    poses = np.stack([np.eye(4)] * 7)
    poses[:6, 0, 3] = [0.0, 1.0, 2.0, 40.0, 41.0, 90.0]  # frames 0-2 one place, 3-4 another, 5 a third
    seq = CachedSequence("toy", images.astype(np.float16), poses, SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    database = np.arange(6)
    plain = RerankScorer(base, candidates=6).scores(6, database)
    separated = RerankScorer(base, candidates=6, place_separation_m=5.0)
    assert "places 5 m" in separated.name
    scores = separated.scores(6, database)
    order = np.argsort(-plain, kind="stable")
    want = order[greedy_distinct(poses[order, 0, 3].tolist(), 5.0)]
    assert np.argsort(-scores, kind="stable").tolist() == want.tolist()
    assert order.tolist() != want.tolist()  # the separation changed the order: the check is not vacuous
    assert scores[want[0]] == pytest.approx(plain[want[0]] + DISTINCT_OFFSET)  # best first, shifted alike
    kept = scores - plain == DISTINCT_OFFSET
    assert kept.sum() == 3  # one per place
    # a direct call gives the same, and 0 m leaves the scores as they are
    direct = separated_scores(plain[database] - RERANK_OFFSET, poses[database, :3, 3], 5.0) + RERANK_OFFSET
    np.testing.assert_allclose(direct, scores)
    np.testing.assert_array_equal(separated_scores(plain, poses[:6, :3, 3], 0.0), plain)
    with pytest.raises(ValueError, match="place_separation_m"):
        RerankScorer(base, candidates=6, place_separation_m=-1.0)


def test_rerank_rows_add_one_option_per_row_in_order() -> None:
    from model.evaluate import rerank_rows

    rows = rerank_rows(True, (0.0, -3.6, 3.6), 0.005, 25, 0.3, 2.0, 10.0, 2.0, 2.0)
    assert len(rows) == 9 and rows[0] == {}
    assert rows[-1] == {"ring_key": True, "lateral_offsets_m": (0.0, -3.6, 3.6), "lateral_penalty": 0.005,
                        "ring_key_candidates": 25, "descriptor_weight": 0.3, "bev_weight": 2.0,
                        "place_separation_m": 10.0, "candidate_separation_m": 2.0,
                        "ring_key_separation_m": 2.0}
    assert all(rows[i].items() <= rows[i + 1].items() for i in range(8))  # cumulative
    assert rerank_rows(False, (0.0,), 0.0, 0, 0.0, 2.0, 0.0) == [{}, {"bev_weight": 2.0}]
    assert rerank_rows(False, (0.0,), 0.0, 0, 0.0, 2.0, 0.0, verify_weight=1.0) == [
        {}, {"bev_weight": 2.0}, {"bev_weight": 2.0, "verify_weight": 1.0}]


def test_distinct_candidates_reach_past_near_copies_in_the_descriptor_order() -> None:
    from model.rerank import CANDIDATE_POOL_FACTOR

    n = 12
    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(n)])
    # descriptor order of the database (frames 0-10) against the query (frame 11): 0, 1, 2, ..., 10
    angles = np.radians(np.r_[np.arange(n - 1) * 5.0, 0.0])
    descriptors = np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)
    poses = np.stack([np.eye(4)] * n)
    poses[:n - 1, 0, 3] = [0.0, 0.5, 1.0, 1.5, 2.0, 30.0, 30.5, 60.0, 90.0, 120.0, 150.0]
    seq = CachedSequence("toy", images.astype(np.float16), poses, SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    database = np.arange(n - 1)
    descriptor = np.asarray(base.scores(n - 1, database), dtype=np.float64)
    plain = RerankScorer(base, candidates=3)
    assert sorted(plain.candidate_positions(n - 1, database, descriptor).tolist()) == [0, 1, 2]
    distinct = RerankScorer(base, candidates=3, candidate_separation_m=5.0)
    assert "distinct candidates 5 m" in distinct.name
    # the pool is the descriptor's best 3 x CANDIDATE_POOL_FACTOR frames; one frame per place, best first
    assert CANDIDATE_POOL_FACTOR * 3 >= 8
    assert distinct.candidate_positions(n - 1, database, descriptor).tolist() == [0, 5, 7]
    # fewer places than candidates in the pool: the suppressed frames fill up, in descriptor order
    few = RerankScorer(base, candidates=8, candidate_separation_m=200.0)
    assert few.candidate_positions(n - 1, database, descriptor).tolist() == [0, 1, 2, 3, 4, 5, 6, 7]
    with pytest.raises(ValueError, match="candidate_separation_m"):
        RerankScorer(base, candidates=3, candidate_separation_m=-1.0)


def test_distinct_ring_key_candidates_reach_past_near_copies_by_ring_key() -> None:
    n = 9
    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(n)])
    descriptors = np.tile(np.array([[1.0, 0.0]], dtype=np.float32), (n, 1))
    poses = np.stack([np.eye(4)] * n)
    poses[:n - 1, 0, 3] = [0.0, 0.5, 1.0, 1.5, 40.0, 40.5, 80.0, 120.0]
    seq = CachedSequence("toy", images.astype(np.float16), poses, SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    database = np.arange(n - 1)
    descriptor = np.asarray(base.scores(n - 1, database), dtype=np.float64)
    keys = np.zeros((n, 1))
    keys[:n - 1, 0] = [7.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5]  # by ring key: 7, 1, 2, 3, 4, 5, 6, 0
    plain = RerankScorer(base, candidates=1, ring_key_candidates=3)
    distinct = RerankScorer(base, candidates=1, ring_key_candidates=3, ring_key_separation_m=5.0)
    assert "distinct ring-key candidates 5 m" in distinct.name
    for scorer in (plain, distinct):
        scorer.ring_keys, scorer.query_ring_keys = keys, keys
    # the descriptor's one candidate is frame 0 (all tie; the first wins), then the ring key's
    assert plain.candidate_positions(n - 1, database, descriptor).tolist() == [0, 1, 2, 7]
    # one ring-key candidate per place: 7 (x = 120), 1 (x = 0.5), 4 (x = 40); 2 and 3 are near 1
    top = distinct.candidate_positions(n - 1, database, descriptor)
    assert top[0] == 0 and sorted(top[1:].tolist()) == [1, 4, 7]
    with pytest.raises(ValueError, match="ring_key_separation_m"):
        RerankScorer(base, candidates=1, ring_key_separation_m=-1.0)


def test_candidate_scores_depend_on_each_candidate_alone() -> None:
    """A candidate's score depends on it and the query alone: scored together or in parts, it agrees."""
    n = 7
    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(n - 1)]
                      + [project(rotate_z(scene_points(SPEC, seed=2), 20.0), SPEC).range])
    angles = np.radians(np.arange(n) * 7.0)
    descriptors = np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)
    seq = CachedSequence("toy", images.astype(np.float16), np.stack([np.eye(4)] * n), SPEC)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    scorer = RerankScorer(base, candidates=6, ring_key=True, lateral_offsets_m=(0.0, -1.0, 1.0),
                          lateral_penalty=0.01, descriptor_weight=0.3)
    database = np.arange(n - 1)
    descriptor = np.asarray(base.scores(n - 1, database), dtype=np.float64)
    every = scorer.candidate_scores(n - 1, database, database, descriptor)
    parts = np.concatenate([scorer.candidate_scores(n - 1, database, database[[4, 1]], descriptor),
                            scorer.candidate_scores(n - 1, database, database[[0, 2, 3, 5]], descriptor)])
    np.testing.assert_allclose(parts, every[[4, 1, 0, 2, 3, 5]], rtol=0, atol=1e-9)
    assert len(np.unique(np.round(every, 6))) == len(every)  # the check compares distinct values


def test_nearest_agreeing_hands_the_top_to_the_nearest_frame_that_places_the_query_alike() -> None:
    from model.rerank import nearest_agreeing

    # the best candidate (0) stands 9 m from where it places the query; 1 places it alike and stands 1 m
    # from there; 2 stands nearer still but places the query 30 m away (another pass); 3 agrees, farther
    candidates = np.array([[9.0, 0.0], [1.0, 0.0], [0.5, 0.0], [6.0, 0.0]])
    placed = np.array([[0.0, 0.0], [1.5, 0.0], [30.0, 0.0], [0.0, 1.0]])
    assert nearest_agreeing(0, candidates, placed, tolerance_m=2.0) == 1
    assert nearest_agreeing(0, candidates, placed, tolerance_m=40.0) == 2  # a loose tolerance lets 2 in
    assert nearest_agreeing(0, candidates, placed, tolerance_m=1.0) == 3  # 1 (1.5 m off) no longer agrees
    assert nearest_agreeing(0, candidates, placed, tolerance_m=0.0) == 0  # the best agrees with itself
    # NaN placements agree with nothing, and the best keeps the top when nothing agrees with it
    assert nearest_agreeing(0, candidates, np.full((4, 2), np.nan), tolerance_m=5.0) == 0
    # with a heading tolerance, a candidate must also turn the query alike: 1 turns it 30 deg off (and 3 by
    # 350 deg, 10 deg the short way round)
    headings = np.array([170.0, -160.0, 170.0, 160.0])
    assert nearest_agreeing(0, candidates, placed, 2.0, headings, heading_tolerance_deg=20.0) == 3
    assert nearest_agreeing(0, candidates, placed, 2.0, headings, heading_tolerance_deg=40.0) == 1
    assert nearest_agreeing(0, candidates, placed, 2.0, headings, heading_tolerance_deg=5.0) == 0
    with pytest.raises(ValueError, match="heading"):
        nearest_agreeing(0, candidates, placed, 8.0, heading_tolerance_deg=20.0)


def test_rerank_scorer_hands_the_top_to_the_nearest_agreeing_frame() -> None:
    from model.evaluate import nearest_swapped

    # one yard (the query's, taken at x = 1 m) seen from 0.5 m ahead (a noisier scan), 4 m and 8 m ahead;
    # three other yards far away
    yard = scene_points(SPEC, seed=0)
    rng = np.random.default_rng(0)
    frames, xs = [], []
    for ahead, noise in ((0.5, 0.6), (4.0, 0.0), (8.0, 0.0)):
        points = yard - np.array([ahead, 0.0, 0.0])
        points[:, :2] += rng.normal(0.0, noise, (len(points), 2)) if noise else 0.0
        frames.append(points)
        xs.append(1.0 + ahead)
    frames += [scene_points(SPEC, seed=s) for s in (1, 2, 3)] + [yard]
    xs += [100.0, 200.0, 300.0, 1.0]
    n = len(frames)
    poses = np.stack([np.eye(4)] * n)
    poses[:, 0, 3] = xs
    images = np.stack([project(p, SPEC).range for p in frames]).astype(np.float16)
    seq = CachedSequence("toy", images, poses, SPEC)
    angles = np.radians(np.arange(n) * 4.0)
    descriptors = np.stack([np.cos(angles), np.sin(angles)], axis=1).astype(np.float32)
    base = NetworkScorer(FixedEncoder(descriptors), seq, EvalConfig(exclusion=0), progress=False)
    database, query = np.arange(n - 1), n - 1
    plain = RerankScorer(base, 6, bev_weight=2.0)
    nearest = RerankScorer(base, 6, bev_weight=2.0, nearest_tolerance_m=8.0)
    before, after = plain.scores(query, database), nearest.scores(query, database)
    # the frame 4 m ahead scores best; the one 0.5 m ahead stands nearer the query
    assert int(np.argmax(before)) == 1 and int(np.argmax(after)) == 0
    descriptor = np.asarray(base.scores(query, database), dtype=np.float64)
    top = plain.candidate_positions(query, database, descriptor)
    terms = plain.candidate_terms(query, database, top, descriptor)
    swapped = nearest_swapped(before, top, poses[database[top]], terms["bev_shift_m"], 8.0)
    np.testing.assert_array_equal(after, swapped)
    # with the heading checked too (every frame of the yard was taken at the query's heading)
    turned = RerankScorer(base, 6, bev_weight=2.0, nearest_tolerance_m=8.0,
                          nearest_heading_tolerance_deg=20.0)
    np.testing.assert_array_equal(turned.scores(query, database), nearest_swapped(
        before, top, poses[database[top]], terms["bev_shift_m"], 8.0, terms["bev_yaw_deg"], 20.0))
    assert int(np.argmax(turned.scores(query, database))) == 0
    with pytest.raises(ValueError, match="BEV"):
        RerankScorer(base, 6, nearest_tolerance_m=8.0)
