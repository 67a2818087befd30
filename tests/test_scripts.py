"""The diagnostic scripts' pure parts."""

import numpy as np

from scripts.overlap_vs_distance import without_ground


def test_without_ground_removes_exactly_the_low_pixels() -> None:
    elevations = np.array([10.0, 0.0, -10.0, -30.0])  # rows, degrees
    ranges = np.array([[5.0, -1.0], [5.0, 5.0], [5.0, 12.0], [2.0, 5.0]], dtype=np.float32)
    out = without_ground(ranges, elevations, below_z=-1.4)
    # heights r * sin(elev): row 2: -0.87 / -2.08 m, row 3: -1.0 / -2.5 m
    expected = np.array([[5.0, -1.0], [5.0, 5.0], [5.0, -1.0], [2.0, -1.0]], dtype=np.float32)
    np.testing.assert_array_equal(out, expected)
    np.testing.assert_array_equal(ranges[2], [5.0, 12.0])  # the input is not modified
