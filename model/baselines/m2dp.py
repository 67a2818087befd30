"""M2DP (He, Wang & Zhang, IROS 2016) through the PyPI package ``m2dp`` (``pip install m2dp scikit-learn``).

The package projects the PCA-aligned cloud onto 64 planes (4 azimuths x 16 elevations), counts points in a
16 x 8 polar grid on each, stacks the counts into a 64 x 128 signature matrix A and returns the first left
and right singular vectors of A, ``[u0 (64), v0 (128)]`` = 192 values. Scans are compared by the Euclidean
distance, as in the paper. The points are the back-projected range image (``unproject``), exactly what
Scan Context gets.

One change to the package's output: a singular-vector pair is defined only up to a common sign (``u s v^T =
(-u) s (-v)^T``) and LAPACK picks either, so two near-identical scans could come out with opposite signs.
A is a matrix of non-negative counts, so its first singular vectors can be chosen non-negative; ``describe``
flips the descriptor so that its sum is >= 0, which makes the L2 distance meaningful.
"""

from __future__ import annotations

import numpy as np

from model.range_image import LidarSpec, unproject

DIM: int = 192
MIN_POINTS: int = 16
"""Scans with fewer points get the zero descriptor (PCA and the 64 x 128 histograms need some points)."""

INSTALL_HINT = "pip install m2dp scikit-learn  (or: pip install -e '.[baselines]')"


def load_m2dp():
    try:
        from m2dp import M2DP
    except ImportError as exc:  # m2dp itself, or scikit-learn which it imports
        raise ImportError(f"the M2DP baseline needs the packages m2dp and scikit-learn: "
                          f"{INSTALL_HINT}") from exc
    return M2DP


class M2DPDescriptor:
    """Args: spec of the range images (for ``describe``)."""

    def __init__(self, spec: LidarSpec) -> None:
        self.spec = spec
        self.name = "m2dp"
        self._m2dp = load_m2dp()

    def describe_points(self, xyz: np.ndarray) -> np.ndarray:
        """Points ``[N, 3]`` (sensor frame) -> the 192-d descriptor, sign fixed so that its sum is >= 0."""
        xyz = np.asarray(xyz, dtype=np.float64)
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        if len(xyz) < MIN_POINTS:
            return np.zeros(DIM)
        descriptor, _ = self._m2dp(xyz)
        descriptor = np.asarray(descriptor, dtype=np.float64)
        return -descriptor if descriptor.sum() < 0 else descriptor

    def describe(self, range_image: np.ndarray) -> np.ndarray:
        xyz, _ = unproject(np.asarray(range_image), self.spec)
        return self.describe_points(xyz)

    def distance(self, a: np.ndarray, b: np.ndarray) -> float:
        return float(np.linalg.norm(np.asarray(a) - np.asarray(b)))
