"""A tiny ray-cast LiDAR scene for tests: a walled yard with pillars, seen from a sensor near its centre.

Deterministic for a given seed, asymmetric (so that yaw is well defined), and dense enough that every
pixel of a 900-column range image receives points.
"""

from __future__ import annotations

import math

import numpy as np

from model.range_image import LidarSpec

SENSOR_HEIGHT_M = 1.7
AZIMUTH_SAMPLES = 3600
YARD = (-23.0, 31.0, -14.0, 19.0)  # xmin, xmax, ymin, ymax of the walls, metres
PILLARS = 12


def rotate_z(points: np.ndarray, angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


def scene_points(spec: LidarSpec, seed: int = 0) -> np.ndarray:
    """Points ``[N, 3]`` of one sweep: one ray per (beam centre elevation, azimuth sample)."""
    rng = np.random.default_rng(seed)
    centres = np.stack([rng.uniform(-18, 26, PILLARS), rng.uniform(-10, 15, PILLARS)], axis=1)
    centres = centres[np.linalg.norm(centres, axis=1) > 4.0]
    radii = rng.uniform(0.3, 1.5, len(centres))
    az = (np.arange(AZIMUTH_SAMPLES) + 0.5) * (2 * math.pi / AZIMUTH_SAMPLES) - math.pi
    dx, dy = np.cos(az), np.sin(az)
    xmin, xmax, ymin, ymax = YARD
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, xmax / dx, xmin / dx)
        ty = np.where(dy > 0, ymax / dy, ymin / dy)
    t_wall = np.minimum(np.abs(tx), np.abs(ty))
    b = dx[:, None] * centres[None, :, 0] + dy[:, None] * centres[None, :, 1]
    disc = b**2 - (centres**2).sum(1)[None] + radii[None] ** 2
    t_pillar = np.where((disc > 0) & (b > 0), b - np.sqrt(np.maximum(disc, 0.0)), np.inf).min(axis=1)
    t_horizontal = np.minimum(t_wall, t_pillar)  # [A]
    points = []
    for el in np.radians(spec.beam_elevations_deg()):
        t = t_horizontal.copy()
        if el < 0:
            t = np.minimum(t, SENSOR_HEIGHT_M / math.tan(-el))
        r = t / math.cos(el)
        horizontal = r * math.cos(el)
        points.append(np.stack([horizontal * dx, horizontal * dy, r * math.sin(el)], 1))
    return np.concatenate(points)
