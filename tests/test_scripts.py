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
