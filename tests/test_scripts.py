"""The diagnostic scripts' pure parts."""

import numpy as np
import pytest

from scripts.overlap_vs_distance import without_ground


def test_without_ground_removes_exactly_the_low_pixels() -> None:
    elevations = np.array([10.0, 0.0, -10.0, -30.0])  # rows, degrees
    ranges = np.array([[5.0, -1.0], [5.0, 5.0], [5.0, 12.0], [2.0, 5.0]], dtype=np.float32)
    out = without_ground(ranges, elevations, below_z=-1.4)
    # heights r * sin(elev): row 2: -0.87 / -2.08 m, row 3: -1.0 / -2.5 m
    expected = np.array([[5.0, -1.0], [5.0, 5.0], [5.0, -1.0], [2.0, -1.0]], dtype=np.float32)
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(ranges[2], [5.0, 12.0])  # the input is not modified


def test_yaw_flip_study_correlation_peaks_at_the_roll() -> None:
    from model.rerank import COLUMN_POOL
    from scripts.yaw_flip_study import best_near, correlation_curve

    rng = np.random.default_rng(3)
    image = rng.uniform(2.0, 60.0, size=(64, 900)).astype(np.float32)
    shift = 7
    curve = correlation_curve(np.roll(image, COLUMN_POOL * shift, axis=1), image)
    peak = (-shift) % len(curve)  # model.yaw's convention: c[s] = <q[u], r[u + s]>
    assert int(np.argmax(curve)) == peak
    assert curve[peak] == pytest.approx(1.0, abs=1e-5)
    assert best_near(curve, peak + 2, 2) == curve.max()  # the window includes its ends
    assert best_near(curve, 0, shift) == curve.max()  # and wraps around
    assert best_near(curve, len(curve) // 2, 2) < 0.5


def test_rerank_misses_heading_is_the_yaw_of_the_pose() -> None:
    from scripts.rerank_misses import heading_deg

    poses = np.stack([np.eye(4)] * 3)
    for k, yaw in enumerate((0.0, 90.0, -135.0)):
        c, s = np.cos(np.radians(yaw)), np.sin(np.radians(yaw))
        poses[k, :2, :2] = [[c, -s], [s, c]]
    np.testing.assert_allclose(heading_deg(poses), [0.0, 90.0, -135.0], atol=1e-9)


def test_rerank_misses_in_query_frame_is_ahead_and_left() -> None:
    from scripts.rerank_misses import in_query_frame

    pose = np.eye(4)
    pose[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # heading +y (90 deg)
    pose[:2, 3] = [10.0, 5.0]
    np.testing.assert_allclose(in_query_frame(pose, np.array([10.0, 8.0])), [3.0, 0.0], atol=1e-12)  # ahead
    np.testing.assert_allclose(in_query_frame(pose, np.array([8.0, 5.0])), [0.0, 2.0], atol=1e-12)  # left


def test_rerank_misses_moved_view_of_zero_is_the_scan_and_a_move_matches_the_moved_scan() -> None:
    from model.range_image import LidarSpec, project
    from scripts.rerank_misses import moved_views

    spec = LidarSpec("toy", beams=16, width=180, fov_up_deg=2.0, fov_down_deg=24.0, max_range=80.0)
    angles = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    heights = np.tile(np.linspace(-2.0, 3.0, 20), 1000)
    wall = np.stack([20 * np.cos(angles), 20 * np.sin(angles), heights], axis=1)  # a round wall, 20 m
    image = project(wall, spec).range
    views = moved_views(image, spec, (0.0, 5.0))
    np.testing.assert_array_equal(views[0], image)
    direct = project(wall - np.array([5.0, 0.0, 0.0]), spec).range  # the wall seen from 5 m ahead
    both = (views[1] > 0) & (direct > 0)
    assert both.sum() > 200
    assert np.median(np.abs(views[1][both] - direct[both])) < 0.5
    assert np.median(np.abs(image[both] - direct[both])) > 2.0  # the move changed the ranges
