"""Range-image alignment and the re-ranking terms (model/rerank.py); the recogniser: test_recognizer.py."""

from __future__ import annotations

import numpy as np
import pytest

from model.range_image import PRESETS, project
from model.rerank import align, alignment_input, rerank_order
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


def test_fused_score_subtracts_the_scaled_ring_key_distance() -> None:
    from model.rerank import fused_score

    got = fused_score(np.array([0.9, 0.8]), np.array([2.0, 0.0]), weight=0.5, scale=1.0)
    np.testing.assert_allclose(got, [-0.1, 0.8])
    assert rerank_order(got).tolist() == [1, 0]  # a far better ring key overturns a small alignment lead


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



def test_align_lateral_equals_estimate_yaw_batch_view_by_view_bit_for_bit() -> None:
    """The candidates' spectra are computed once for every view; the values are those of one
    ``estimate_yaw_batch`` per view (the peak of the penalised score chosen per candidate)."""
    from model.rerank import COLUMN_POOL, ROW_POOL, align_lateral, lateral_views, penalised
    from model.yaw import estimate_yaw_batch

    images = np.stack([project(rotate_z(scene_points(SPEC, seed=s % 3), 11.0 * s), SPEC).range
                       for s in range(5)])
    query = project(rotate_z(scene_points(SPEC, seed=1), 40.0), SPEC).range
    offsets = (0.0, -3.6, 3.6)
    pooled = alignment_input(images, ROW_POOL, COLUMN_POOL)
    per_view = [estimate_yaw_batch(alignment_input(v, ROW_POOL, COLUMN_POOL), pooled)
                for v in lateral_views(query, SPEC, offsets)]
    yaws, scores, chosen = align_lateral(query, images, SPEC, offsets, 0.01)
    best = np.argmax(penalised(np.stack([s for _, s in per_view]), np.array(offsets)[:, None], 0.01), axis=0)
    columns = np.arange(len(images))
    np.testing.assert_array_equal(yaws, np.stack([y for y, _ in per_view])[best, columns])
    np.testing.assert_array_equal(scores, np.stack([s for _, s in per_view])[best, columns])
    np.testing.assert_array_equal(chosen, np.array(offsets)[best])
