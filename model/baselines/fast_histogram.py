"""Fast Histogram (Roehling, Mack & Schulz, IROS 2015): a normalised histogram of point ranges, compared
with the 1-D Wasserstein (earth mover's) distance. Rotation invariant by construction, no yaw.
"""

from __future__ import annotations

import numpy as np

from model.range_image import LidarSpec

BINS: int = 80


class FastHistogram:
    """Args: spec of the range images (its max_range bounds the histogram), number of bins."""

    def __init__(self, spec: LidarSpec, bins: int = BINS) -> None:
        self.spec = spec
        self.bins = bins
        self.name = "fast_histogram"

    def describe(self, range_image: np.ndarray) -> np.ndarray:
        ranges = np.asarray(range_image, dtype=np.float64).reshape(-1)
        ranges = ranges[ranges > 0]
        hist, _ = np.histogram(ranges, bins=self.bins, range=(0.0, self.spec.max_range))
        total = hist.sum()
        return hist / total if total > 0 else hist.astype(np.float64)

    def distance(self, a: np.ndarray, b: np.ndarray) -> float:
        """Wasserstein-1 distance in metres between the two range distributions."""
        bin_width = self.spec.max_range / self.bins
        return float(np.abs(np.cumsum(a) - np.cumsum(b)).sum() * bin_width)
