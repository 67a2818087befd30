"""Bird's-eye-view registration (model/bev.py)."""

from __future__ import annotations

import numpy as np
import pytest

from model.bev import (
    BevConfig,
    occupancy,
    placed_query_heading_deg,
    placed_query_xy,
    raised_points,
    register,
    rotated,
)
from model.range_image import PRESETS, project, unproject
from tests.scenes import SENSOR_HEIGHT_M, rotate_z, scene_points

SPEC = PRESETS["HDL-64E"]


def _image(points: np.ndarray) -> np.ndarray:
    return project(points, SPEC).range


def _moved(points: np.ndarray, yaw_deg: float, shift_xy: tuple[float, float]) -> np.ndarray:
    """The points in the frame of a sensor for which the scene looks turned by yaw_deg and shifted."""
    return rotate_z(points, yaw_deg) + np.array([shift_xy[0], shift_xy[1], 0.0])


def test_raised_points_leave_out_the_ground_and_keep_walls_and_pillars() -> None:
    image = _image(scene_points(SPEC))
    xyz, _ = unproject(image, SPEC)
    got = raised_points(image, SPEC, raised_m=0.5)
    expected = xyz[xyz[:, 2] > -SENSOR_HEIGHT_M + 0.5, :2]
    assert len(got) == len(expected) > 1000
    np.testing.assert_allclose(np.sort(got, axis=0), np.sort(expected, axis=0), atol=1e-3)
    with pytest.raises(ValueError, match="shape"):
        raised_points(image[:, :10], SPEC)
    assert raised_points(np.full(SPEC.shape, -1.0, dtype=np.float32), SPEC).shape == (0, 2)


def test_occupancy_puts_points_in_their_cells_and_drops_the_outside() -> None:
    config = BevConfig(cell_m=2.0, radius_m=10.0)
    grid = occupancy(np.array([[0.5, 0.5], [-9.9, 9.9], [12.0, 0.0], [-3.0, 1.0]]), config)
    assert grid.shape == (10, 10) and grid.sum() == 3
    assert grid[5, 5] == grid[0, 9] == grid[3, 5] == 1.0


@pytest.mark.parametrize(("yaw", "shift", "cell"), [(40.0, (6.0, -4.0), 1.0), (-120.0, (-14.0, 8.0), 2.0),
                                                    (180.0, (0.0, 22.0), 2.0)])
def test_register_recovers_a_known_turn_and_shift(yaw: float, shift: tuple[float, float],
                                                  cell: float) -> None:
    points = scene_points(SPEC)
    config = BevConfig(cell_m=cell)
    query = raised_points(_image(points), SPEC)
    candidate = occupancy(raised_points(_image(_moved(points, yaw, shift)), SPEC), config)
    match = register(query, candidate[None], config)
    assert abs((match.yaw_deg[0] - yaw + 180.0) % 360.0 - 180.0) < 1e-6
    np.testing.assert_allclose(match.shift_m[0], shift, atol=cell)
    assert match.score[0] > 0.5


def test_the_same_place_scores_above_other_places() -> None:
    config = BevConfig(cell_m=2.0)
    points = scene_points(SPEC, seed=0)
    query = raised_points(_image(points), SPEC)
    same = occupancy(raised_points(_image(_moved(points, 70.0, (9.0, 3.0))), SPEC), config)
    others = [occupancy(raised_points(_image(_moved(scene_points(SPEC, seed=s), 70.0, (9.0, 3.0))), SPEC),
                        config) for s in (1, 2, 3)]
    scores = register(query, np.stack([same, *others]), config).score
    assert int(np.argmax(scores)) == 0
    assert scores[0] - scores[1:].max() > 0.05  # the other seeds share the yard's walls, not its pillars


def test_shifts_beyond_the_limit_are_not_searched() -> None:
    points = scene_points(SPEC)
    query = raised_points(_image(points), SPEC)
    wide, narrow = BevConfig(cell_m=1.0, max_shift_m=30.0), BevConfig(cell_m=1.0, max_shift_m=5.0)
    image = _image(_moved(points, 0.0, (12.0, 0.0)))
    far = register(query, occupancy(raised_points(image, SPEC), wide)[None], wide)
    near = register(query, occupancy(raised_points(image, SPEC), narrow)[None], narrow)
    np.testing.assert_allclose(far.shift_m[0], (12.0, 0.0), atol=1.0)
    assert np.hypot(*near.shift_m[0]) <= 5.0
    assert near.score[0] < far.score[0] - 0.1


@pytest.mark.parametrize("config", [BevConfig(), BevConfig(cell_m=2.0), BevConfig(cell_m=0.5, radius_m=20.0,
                                                                                  max_shift_m=15.0)])
def test_the_fft_leaves_room_for_every_searched_shift(config: BevConfig) -> None:
    assert config.fft_size >= config.cells + config.max_shift_m / config.cell_m


def test_register_handles_no_candidates_and_an_empty_query() -> None:
    config = BevConfig(cell_m=2.0)
    match = register(np.zeros((0, 2)), np.zeros((0, config.cells, config.cells)), config)
    assert match.score.shape == (0,) and match.shift_m.shape == (0, 2)
    grid = occupancy(raised_points(_image(scene_points(SPEC)), SPEC), config)
    assert register(np.zeros((0, 2)), grid[None], config).score.tolist() == [0.0]
    with pytest.raises(ValueError, match="BEV config"):
        BevConfig(yaw_steps=0)


def test_relative_yaw_is_the_alignment_convention_and_combined_yaw_switches_past_the_threshold() -> None:
    from model.rerank import align, combined_yaw

    points = scene_points(SPEC)
    query, turned = _image(points), _image(rotate_z(points, 40.0))
    config = BevConfig(cell_m=1.0)
    match = register(raised_points(query, SPEC), occupancy(raised_points(turned, SPEC), config)[None], config)
    alignment_yaw, _ = align(query, turned[None])
    assert abs(match.relative_yaw_deg[0] - alignment_yaw[0]) < 1.5  # both -40: the query is the turned scan
    assert abs(match.relative_yaw_deg[0] + 40.0) < 1e-6              # turned back by 40 deg
    np.testing.assert_allclose(combined_yaw([10.0, 10.0, 179.0, -90.0], [14.0, 16.0, -178.0, 90.0], 5.0),
                               [10.0, 16.0, 179.0, 90.0])  # 4 and 3 deg apart (across +-180) stay
    assert combined_yaw([0.0], [180.0], 180.0).tolist() == [0.0]  # 180: the alignment's always


def test_rotated_turns_points_counter_clockwise() -> None:
    np.testing.assert_allclose(rotated(np.array([[1.0, 0.0]]), np.pi / 2), [[0.0, 1.0]], atol=1e-12)


def test_bench_rerank_parses_reaches_with_the_service_yaw_steps_by_default() -> None:
    from bench.rerank import parse_reaches
    from model.bev import YAW_STEPS

    assert parse_reaches("40/30,60/40/36") == [(40.0, 30.0, YAW_STEPS), (60.0, 40.0, 36)]
    with pytest.raises(ValueError, match="R/S"):
        parse_reaches("40")
    with pytest.raises(ValueError, match="R/S"):
        parse_reaches("40/30/36/1")


def test_fft_sides_are_the_smallest_fast_size_that_fits() -> None:
    from model.bev import fast_fft_size

    fast = sorted({f * 2 ** a for f in (1, 3, 5, 9) for a in range(12)})
    for need in range(1, 400):
        assert fast_fft_size(need) == next(n for n in fast if n >= need)
    assert BevConfig(radius_m=40.0, max_shift_m=30.0).fft_size == 64  # 40 + 15 cells
    assert BevConfig(radius_m=40.0, max_shift_m=50.0).fft_size == 72
    assert BevConfig(radius_m=60.0, max_shift_m=40.0).fft_size == 80  # 60 + 20 cells: not 96 or 128
    assert BevConfig(fft_side=96).fft_size == 96
    with pytest.raises(ValueError, match="FFT side"):
        fast_fft_size(0)
    with pytest.raises(ValueError, match="wraps shifts"):
        BevConfig(fft_side=79)  # 60 cells + 20 of shift


def _brute_force_correlations(query: np.ndarray, candidate: np.ndarray, config: BevConfig) -> np.ndarray:
    """Normalised counts of shared cells at every searched shift d, in ``searched_shifts``' order, by
    explicit shifting (no FFT): the sum over x of query[x] * candidate[x + d]."""
    from model.bev import searched_shifts

    n = config.cells
    norm = np.sqrt(float(query.sum()) * float(candidate.sum()))
    values = []
    for dx, dy in searched_shifts(config):
        shared = 0.0
        for x in range(max(0, -dx), min(n, n - dx)):
            ys = slice(max(0, -dy), min(n, n - dy))
            shared += float(query[x, ys] @ candidate[x + dx, ys.start + dy:ys.stop + dy])
        values.append(shared / norm)
    return np.array(values)


def test_register_equals_explicit_shifting_and_does_not_depend_on_the_fft_side() -> None:
    from model.bev import searched_shifts, yaw_correlations

    config = BevConfig(cell_m=2.0, radius_m=16.0, max_shift_m=8.0, yaw_steps=4)  # 16 cells, 4-cell shifts
    rng = np.random.default_rng(3)
    query_xy = rng.uniform(-16.0, 16.0, (60, 2))
    candidates = [occupancy(query_xy + shift, config) for shift in ((4.0, -2.0), (0.0, 0.0))]
    candidates.append(np.ones((config.cells, config.cells), dtype=np.float32))  # wraps if the side is short
    candidates.append((rng.random((config.cells, config.cells)) < 0.2).astype(np.float32))
    # one query cell, two candidate cells at (+2, +1) and (-3, -2) cells from it: a tie that the first
    # searched shift, (2, 1), must win (rows run 0, 1, .., then the negative lags)
    lone_xy = np.array([[1.0, 1.0]])
    lone = occupancy(lone_xy, config)
    (qx,), (qy,) = np.nonzero(lone)
    pair = np.zeros_like(lone)
    pair[qx + 2, qy + 1] = pair[qx - 3, qy - 2] = 1.0
    assert tuple(register(lone_xy, pair[None], config).shift_m[0] / config.cell_m) == (2, 1)

    match = register(query_xy, np.stack(candidates), config)
    expected = [[_brute_force_correlations(occupancy(rotated(query_xy, yaw), config), c, config)
                 for c in candidates] for yaw in config.yaws_rad]
    for k, corr in enumerate(yaw_correlations(query_xy, np.stack(candidates), config)):
        np.testing.assert_allclose(corr.numpy(), np.array(expected[k]), rtol=0, atol=1e-12)
    best = np.array(expected).max(axis=2)  # [yaw, candidate]
    for i in range(len(candidates)):
        k = int(np.argmax(best[:, i]))
        assert match.score[i] == pytest.approx(best[k, i], abs=1e-12)
        assert match.yaw_deg[i] == pytest.approx(np.degrees(config.yaws_rad[k]))
        shift = searched_shifts(config)[int(np.argmax(expected[k][i]))]
        assert tuple(match.shift_m[i] / config.cell_m) == tuple(shift)
    assert config.needed_fft_side == 20 and config.fft_size == 20
    for side in (20, 27, 50):
        other = register(query_xy, np.stack(candidates), BevConfig(**{**config.__dict__, "fft_side": side}))
        np.testing.assert_array_equal(other.score, match.score)
        np.testing.assert_array_equal(other.shift_m, match.shift_m)
        np.testing.assert_array_equal(other.yaw_deg, match.yaw_deg)
    with pytest.raises(ValueError, match="wraps shifts"):
        BevConfig(**{**config.__dict__, "fft_side": 19})


def test_register_refuses_grids_that_are_not_occupancy() -> None:
    config = BevConfig(cell_m=2.0, radius_m=16.0, max_shift_m=8.0, yaw_steps=4)
    with pytest.raises(ValueError, match="0 or 1"):
        register(np.zeros((3, 2)), np.full((1, config.cells, config.cells), 0.5, dtype=np.float32), config)


@pytest.mark.parametrize(("yaw", "position"), [(50.0, (7.0, -5.0)), (-150.0, (-12.0, 18.0))])
def test_the_registration_places_the_query_where_it_stands_on_the_map(yaw: float,
                                                                       position: tuple[float, float]) -> None:
    # the query sensor stands at the map origin; a candidate sensor at `position`, turned by `yaw`
    world = scene_points(SPEC)
    pose = np.eye(4)
    pose[:3, :3] = rotate_z(np.eye(3), yaw).T
    pose[:2, 3] = position
    seen_by_candidate = rotate_z(world - np.array([*position, 0.0]), -yaw)
    config = BevConfig()
    grid = occupancy(raised_points(_image(seen_by_candidate), SPEC), config)
    match = register(raised_points(_image(world), SPEC), grid[None], config)
    placed = placed_query_xy(pose[None], match.shift_m)
    assert np.linalg.norm(placed[0]) <= config.cell_m  # the query's origin, to a cell
    # and its heading (0: the map's x axis), to one of the yaw steps
    heading = placed_query_heading_deg(pose[None], match.relative_yaw_deg)[0]
    assert abs(heading) <= 360.0 / config.yaw_steps / 2 + 1e-6
    # moving the candidate on the map moves the placement with it
    moved = pose.copy()
    moved[:2, 3] += (100.0, -40.0)
    np.testing.assert_allclose(placed_query_xy(moved[None], match.shift_m)[0], placed[0] + (100.0, -40.0))


def test_register_takes_the_peak_of_yaw_correlations_bit_for_bit() -> None:
    """``register`` divides only each yaw's peak count by its norm; the scores, yaws and shifts are those
    of the full normalised correlations of ``yaw_correlations``."""
    import torch

    from model.bev import searched_shifts, yaw_correlations

    config = BevConfig(radius_m=30.0, max_shift_m=10.0, yaw_steps=12)
    rng = np.random.default_rng(5)
    grids = (rng.uniform(size=(6, config.cells, config.cells)) < 0.2).astype(np.float32)
    grids[2] = 0.0  # an empty grid: every correlation 0, the first shift and yaw win
    query = rng.uniform(-25, 25, (300, 2))
    values, peaks = zip(*(corr.max(dim=1) for corr in yaw_correlations(query, grids, config)), strict=True)
    values, peaks = torch.stack(values), torch.stack(peaks)
    best = values.argmax(dim=0).numpy()
    columns = np.arange(len(grids))
    match = register(query, grids, config)
    np.testing.assert_array_equal(match.score, np.maximum(values.numpy()[best, columns], 0.0))
    np.testing.assert_array_equal(match.yaw_deg, np.degrees(config.yaws_rad[best]))
    shifts = searched_shifts(config)[peaks.numpy()[best, columns]] * config.cell_m
    np.testing.assert_array_equal(match.shift_m, shifts)
