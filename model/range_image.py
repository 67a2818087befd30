"""Range Image Encoder: spherical projection of a point cloud, Eq. (1)-(2) of the CCTNet paper.

Conventions (shared by the model, the simulator, the service and the tests):

* A pixel ``(v, u)`` is row ``v`` (0 = highest beam) and column ``u``.
* ``u = floor(w/2 * (1 - atan2(y, x)/pi)) mod w``: the column grows as the azimuth turns clockwise, seen
  from above. Rotating a cloud by ``+k * 360/w`` degrees about z (counter-clockwise) therefore rolls its
  range image by ``-k`` columns: ``project(rotate(P, k)) == roll(project(P), -k, axis=1)``.
* ``v = floor(h * (1 - (asin(z/r) + fov_down)/fov))``, with ``fov_down`` the magnitude of the lowest
  elevation. The paper prints ``+ f_up`` in Eq. (1); that maps the top beam below row 0, so we use the
  form of OverlapNet / OverlapTransformer, which puts the highest beam on row 0 and the lowest on row h-1.
* Several points in one pixel: the closest one wins (ties: the lower point index).
* Invalid (empty) pixels hold ``INVALID_RANGE`` (-1) in the range image and ``-1`` in the index image,
  so that ``valid = range > 0`` as in Eq. (10).
* NaN/inf coordinates, points closer than ``min_range`` and beyond ``max_range`` are dropped.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

INVALID_RANGE: float = -1.0
INVALID_INDEX: int = -1


@dataclass(frozen=True)
class LidarSpec:
    """Geometry of a spinning LiDAR and of its range image.

    Args:
        name: preset name or a free label.
        beams: image height h (number of laser rings).
        width: image width w (columns per revolution).
        fov_up_deg: highest elevation angle, degrees (positive up).
        fov_down_deg: magnitude of the lowest elevation angle, degrees (positive number).
        max_range: points farther than this (metres) are dropped.
        min_range: points closer than this (metres) are dropped (the sensor's own body, r = 0).
    """

    name: str
    beams: int
    width: int
    fov_up_deg: float
    fov_down_deg: float
    max_range: float
    min_range: float = 0.5

    def __post_init__(self) -> None:
        if self.beams < 1 or self.width < 1:
            raise ValueError(f"beams and width must be positive, got {self.beams}x{self.width}")
        if self.fov_up_deg + self.fov_down_deg <= 0:
            raise ValueError("the vertical field of view fov_up + fov_down must be positive")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")

    @property
    def fov_deg(self) -> float:
        return self.fov_up_deg + self.fov_down_deg

    @property
    def shape(self) -> tuple[int, int]:
        return (self.beams, self.width)

    @property
    def column_deg(self) -> float:
        """Azimuth covered by one column, degrees."""
        return 360.0 / self.width

    def beam_elevations_deg(self) -> np.ndarray:
        """Elevation of the centre of each row, top row first (uniform beam spacing)."""
        step = self.fov_deg / self.beams
        return self.fov_up_deg - step * (np.arange(self.beams) + 0.5)

    def column_azimuths_rad(self) -> np.ndarray:
        """Azimuth atan2(y, x) of the centre of each column, radians in (-pi, pi]."""
        u = np.arange(self.width) + 0.5
        return math.pi * (1.0 - 2.0 * u / self.width)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LidarSpec:
        return cls(**data)


def _uniform_beams(top_deg: float, bottom_deg: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.linspace(top_deg, bottom_deg, n))


# Published beam elevations (degrees, top first) of the presets' sensors, from the manufacturers' documents
# (nominal values: each unit's calibration differs by a few hundredths of a degree). Facts only:
# * Velodyne HDL-64E S2 (KITTI's sensor), "HDL-64E S2 User's Manual and Programming Guide" and datasheet:
#   +2.0 to -24.9 deg in two blocks of 32 lasers, the upper block +2.0 to -8.33 deg (~1/3 deg apart), the
#   lower block -8.87 to -24.87 deg (~1/2 deg apart). The beams are not evenly spaced, so the evenly spaced
#   rows of the 64-row image leave some rows empty.
# * Velodyne HDL-32E, "HDL-32E User's Manual" (laser elevation table): +10.67 to -30.67 deg, 1.33 deg apart.
# * Velodyne VLP-16, "VLP-16 User Manual" (vertical angles table): +15 to -15 deg, 2 deg apart.
# * Ouster OS1-64 / OS1-128 (Rev 6), "OS1 Mid-Range High-Resolution Imaging Lidar" datasheet: 45 deg
#   vertical field of view (+22.5 to -22.5 deg), uniform beam spacing.
# * Ouster OS0-64 / OS0-128 (Rev 6), "OS0 Ultra-Wide View High-Resolution Imaging Lidar" datasheet: 90 deg
#   vertical field of view (+45 to -45 deg), uniform beam spacing.
BEAM_ELEVATIONS_DEG: dict[str, tuple[float, ...]] = {
    "HDL-64E": _uniform_beams(2.0, -8.33, 32) + _uniform_beams(-8.87, -24.87, 32),
    "HDL-32E": _uniform_beams(10.67, -30.67, 32),
    "VLP-16": _uniform_beams(15.0, -15.0, 16),
    "OS1-64": _uniform_beams(22.5, -22.5, 64),
    "OS1-128": _uniform_beams(22.5, -22.5, 128),
    "OS0-64": _uniform_beams(45.0, -45.0, 64),
    "OS0-128": _uniform_beams(45.0, -45.0, 128),
}


def _evenly_spaced_preset(name: str, width: int, max_range: float) -> LidarSpec:
    """A preset whose image rows are centred on the sensor's evenly spaced beams: the field of view
    reaches half a beam spacing beyond the outermost beams, so that no beam lies on the image's edge."""
    table = BEAM_ELEVATIONS_DEG[name]
    half = 0.5 * (table[0] - table[-1]) / (len(table) - 1)
    return LidarSpec(name, beams=len(table), width=width, fov_up_deg=round(table[0] + half, 4),
                     fov_down_deg=round(-table[-1] + half, 4), max_range=max_range)


PRESETS: dict[str, LidarSpec] = {
    # KITTI's Velodyne HDL-64E as used by OverlapNet / OverlapTransformer / CCTNet: 64x900, +3/-25 deg,
    # evenly spaced rows (the shipped model's input; see model.canonical).
    "HDL-64E": LidarSpec("HDL-64E", beams=64, width=900, fov_up_deg=3.0, fov_down_deg=25.0, max_range=80.0),
    "HDL-32E": _evenly_spaced_preset("HDL-32E", 900, 80.0),
    "VLP-16": _evenly_spaced_preset("VLP-16", 900, 80.0),
    "OS1-64": _evenly_spaced_preset("OS1-64", 1024, 120.0),
    "OS1-128": _evenly_spaced_preset("OS1-128", 1024, 120.0),
    "OS0-64": _evenly_spaced_preset("OS0-64", 1024, 100.0),
    "OS0-128": _evenly_spaced_preset("OS0-128", 1024, 100.0),
}


def datasheet_elevations_deg(name: str) -> np.ndarray:
    """The published beam elevations (degrees, top first) of a preset's sensor; KeyError if unknown."""
    for key, table in BEAM_ELEVATIONS_DEG.items():
        if key.lower() == name.lower():
            return np.array(table, dtype=np.float64)
    raise KeyError(f"no published beam table for {name!r}; known: {', '.join(BEAM_ELEVATIONS_DEG)}")


def get_preset(name: str) -> LidarSpec:
    """Return a preset by name (case-insensitive); raises KeyError listing the known names."""
    for key, spec in PRESETS.items():
        if key.lower() == name.lower():
            return spec
    raise KeyError(f"unknown LiDAR preset {name!r}; known: {', '.join(PRESETS)}")


@dataclass(frozen=True)
class RangeImage:
    """A projected scan.

    Attributes:
        range: (h, w) float32 metres, ``INVALID_RANGE`` where no point landed.
        index: (h, w) int64 index of the winning point in the input array, ``INVALID_INDEX`` where empty.
    """

    range: np.ndarray
    index: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.range > 0


def pixel_coordinates(xyz: np.ndarray, spec: LidarSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns and ranges of points (no filtering; rows may fall outside [0, h)).

    Args:
        xyz: (N, 3) float array.
    Returns:
        (v, u, r): int64 rows, int64 columns in [0, w), float64 ranges.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    r = np.sqrt(x * x + y * y + z * z)  # np.linalg.norm(xyz, axis=1)'s sum order, a sixth of its time
    yaw = np.arctan2(xyz[:, 1], xyz[:, 0])
    with np.errstate(invalid="ignore", divide="ignore"):
        pitch = np.arcsin(np.clip(xyz[:, 2] / r, -1.0, 1.0))
    u = np.floor(0.5 * spec.width * (1.0 - yaw / math.pi)).astype(np.int64) % spec.width
    fov = math.radians(spec.fov_deg)
    v = np.floor(spec.beams * (1.0 - (pitch + math.radians(spec.fov_down_deg)) / fov))
    v = np.nan_to_num(v, nan=-1.0, posinf=-1.0, neginf=-1.0).astype(np.int64)
    return v, u, r


def project(points: np.ndarray, spec: LidarSpec) -> RangeImage:
    """Project a point cloud to a range image, Eq. (1)-(2).

    Args:
        points: (N, 3+) array; only x, y, z are used.
        spec: the sensor geometry.
    Returns:
        RangeImage with ``range`` (h, w) float32 and ``index`` (h, w) int64.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got shape {points.shape}")
    h, w = spec.shape
    rng = np.full((h, w), INVALID_RANGE, dtype=np.float32)
    idx = np.full((h, w), INVALID_INDEX, dtype=np.int64)
    if len(points) == 0:
        return RangeImage(rng, idx)
    xyz = points[:, :3]
    finite = np.isfinite(xyz[:, 0]) & np.isfinite(xyz[:, 1]) & np.isfinite(xyz[:, 2])
    v, u, r = pixel_coordinates(np.where(finite[:, None], xyz, 0.0), spec)
    keep = finite & (r >= spec.min_range) & (r <= spec.max_range) & (r > 0) & (v >= 0) & (v < h)
    point_ids = np.nonzero(keep)[0]
    if len(point_ids) == 0:
        return RangeImage(rng, idx)
    pixel = v[point_ids] * w + u[point_ids]
    winners = closest_per_pixel(pixel, r[point_ids], h * w)
    flat_r = rng.reshape(-1)
    flat_i = idx.reshape(-1)
    flat_r[pixel[winners]] = r[point_ids[winners]]
    flat_i[pixel[winners]] = point_ids[winners]
    return RangeImage(rng, idx)


def closest_per_pixel(pixel: np.ndarray, ranges: np.ndarray, pixels: int) -> np.ndarray:
    """Indices into ``pixel`` / ``ranges`` (one entry per point, in point order) of each occupied pixel's
    winner: the smallest range, and among equal ranges the first point. The rule of a lexicographic sort by
    (pixel, range, point), which took 10 of a 1.8 MB scan's 18 ms; here one stable sort by pixel (a radix sort
    for 16-bit pixel numbers: 0.4 ms for 115k points) and a minimum per run of equal pixels."""
    if len(pixel) == 0:
        return np.zeros(0, dtype=np.int64)
    key = pixel.astype(np.uint16 if pixels <= np.iinfo(np.uint16).max + 1 else np.int64)
    by_pixel = np.argsort(key, kind="stable")  # a pixel's points stay in point order
    pixel_sorted, ranges_sorted = key[by_pixel], ranges[by_pixel]
    starts = np.flatnonzero(np.r_[True, pixel_sorted[1:] != pixel_sorted[:-1]])
    least = np.minimum.reduceat(ranges_sorted, starts)
    at_least = np.flatnonzero(ranges_sorted == np.repeat(least, np.diff(np.r_[starts, len(key)])))
    runs = pixel_sorted[at_least]
    first = at_least[np.r_[True, runs[1:] != runs[:-1]]]
    return by_pixel[first]


def range_image(points: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """Shorthand for ``project(points, spec).range``."""
    return project(points, spec).range


def unproject(rng: np.ndarray, spec: LidarSpec) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the valid pixels of a range image to points at the pixel centres.

    Used by Over() (Eq. 10) to reproject a reference image into the query frame.

    Returns:
        (xyz, flat_pixel_ids): (M, 3) float64 points in the sensor frame and the pixel each came from.
    """
    rng = np.asarray(rng)
    if rng.shape != spec.shape:
        raise ValueError(f"range image shape {rng.shape} does not match the spec {spec.shape}")
    flat = rng.reshape(-1)
    pix = np.nonzero(flat > 0)[0]
    v, u = np.divmod(pix, spec.width)
    pitch = np.radians(spec.beam_elevations_deg())[v]
    yaw = spec.column_azimuths_rad()[u]
    r = flat[pix].astype(np.float64)
    xyz = np.stack([r * np.cos(pitch) * np.cos(yaw), r * np.cos(pitch) * np.sin(yaw), r * np.sin(pitch)], 1)
    return xyz, pix
