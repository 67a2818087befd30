"""Scan Context (Kim & Kim, IROS 2018): a ring x sector grid of maximum point heights, built here from the
range image (back-projected to points with ``unproject``), so it runs on exactly the data the networks see.

The distance is the mean column-wise cosine distance minimised over column (sector) shifts; the best shift
gives the relative yaw. The ring key (mean of each ring) is rotation invariant and serves as a fast
pre-filter for nearest-neighbour search.
"""

from __future__ import annotations

import math

import numpy as np

from model.range_image import LidarSpec, unproject

RINGS: int = 20
SECTORS: int = 60
MAX_RADIUS_M: float = 80.0
SENSOR_HEIGHT_M: float = 2.0  # added to z so that ground cells are > 0 and empty cells (0) stay distinct
FULL_TURN_DEG: float = 360.0
HALF_TURN_DEG: float = 180.0


class ScanContext:
    """Args: spec of the range images; rings, sectors, max_radius and sensor_height of the grid."""

    def __init__(
        self,
        spec: LidarSpec,
        rings: int = RINGS,
        sectors: int = SECTORS,
        max_radius: float = MAX_RADIUS_M,
        sensor_height: float = SENSOR_HEIGHT_M,
    ) -> None:
        self.spec = spec
        self.rings = rings
        self.sectors = sectors
        self.max_radius = max_radius
        self.sensor_height = sensor_height
        self.name = "scan_context"

    def describe_points(self, xyz: np.ndarray) -> np.ndarray:
        """Points ``[N, 3]`` (sensor frame) -> the ``[rings, sectors]`` grid of max height (0 = empty)."""
        xyz = np.asarray(xyz, dtype=np.float64)
        radius = np.hypot(xyz[:, 0], xyz[:, 1])
        keep = (radius < self.max_radius) & np.isfinite(radius)
        xyz, radius = xyz[keep], radius[keep]
        ring = np.minimum((radius / self.max_radius * self.rings).astype(np.int64), self.rings - 1)
        azimuth = np.arctan2(xyz[:, 1], xyz[:, 0]) + math.pi  # [0, 2 pi]
        sector = np.minimum((azimuth / (2 * math.pi) * self.sectors).astype(np.int64), self.sectors - 1)
        grid = np.zeros((self.rings, self.sectors))
        height = np.maximum(xyz[:, 2] + self.sensor_height, 0.0)
        np.maximum.at(grid, (ring, sector), height)
        return grid

    def describe(self, range_image: np.ndarray) -> np.ndarray:
        xyz, _ = unproject(np.asarray(range_image), self.spec)
        return self.describe_points(xyz)

    @staticmethod
    def ring_key(grid: np.ndarray) -> np.ndarray:
        """Rotation-invariant ``[rings]`` summary: the mean of each ring."""
        return np.asarray(grid).mean(axis=1)

    def ring_keys(self, range_images: np.ndarray) -> np.ndarray:
        """``ring_key(describe(image))`` for a batch ``[N, H, W]`` at once -> ``[N, rings]`` (float64).

        Same grid as ``describe``, computed per pixel from the beam elevation and column azimuth instead of
        through an explicit point cloud, with one scatter-max over the whole batch (2.4x faster than 50
        ``describe`` calls in one measurement on a loaded 2-core machine).
        """
        import torch

        images = np.asarray(range_images, dtype=np.float64)
        if images.ndim != 3 or images.shape[1:] != self.spec.shape:
            raise ValueError(f"expected range images [N, {self.spec.beams}, {self.spec.width}], "
                             f"got {images.shape}")
        pitch = np.radians(self.spec.beam_elevations_deg())[None, :, None]
        azimuth = self.spec.column_azimuths_rad()
        azimuth = np.arctan2(np.sin(azimuth), np.cos(azimuth)) + math.pi  # as describe_points: [0, 2 pi]
        sector = np.minimum((azimuth / (2 * math.pi) * self.sectors).astype(np.int64), self.sectors - 1)
        radius = images * np.cos(pitch)
        height = np.maximum(images * np.sin(pitch) + self.sensor_height, 0.0)
        valid = (images > 0) & (radius < self.max_radius)
        ring = np.minimum((radius / self.max_radius * self.rings).astype(np.int64), self.rings - 1)
        cells = self.rings * self.sectors
        cell = ring * self.sectors + sector[None, None, :] + (np.arange(len(images)) * cells)[:, None, None]
        grid = torch.zeros(len(images) * cells, dtype=torch.float64)
        grid.scatter_reduce_(0, torch.from_numpy(cell[valid]), torch.from_numpy(height[valid]), "amax")
        return grid.view(len(images), self.rings, self.sectors).mean(dim=2).numpy()

    def _shift_distances(self, query: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Mean column cosine distance between ``query`` and ``roll(ref, n)`` for every shift n."""
        q = np.asarray(query, dtype=np.float64)
        distances = np.empty(self.sectors)
        q_norm = np.linalg.norm(q, axis=0)
        for n in range(self.sectors):
            r = np.roll(ref, n, axis=1)
            r_norm = np.linalg.norm(r, axis=0)
            both = (q_norm > 0) & (r_norm > 0)
            if not both.any():
                distances[n] = 1.0
                continue
            cos = (q[:, both] * r[:, both]).sum(axis=0) / (q_norm[both] * r_norm[both])
            distances[n] = float(np.mean(1.0 - cos))
        return distances

    def distance(self, a: np.ndarray, b: np.ndarray) -> float:
        return float(self._shift_distances(a, b).min())

    def relative_yaw(self, query: np.ndarray, ref: np.ndarray) -> float:
        """Yaw in degrees, (-180, 180], at sector resolution (360 / sectors)."""
        shift = int(self._shift_distances(query, ref).argmin())
        yaw = (shift * FULL_TURN_DEG / self.sectors + HALF_TURN_DEG) % FULL_TURN_DEG - HALF_TURN_DEG
        return HALF_TURN_DEG if yaw == -HALF_TURN_DEG else yaw
