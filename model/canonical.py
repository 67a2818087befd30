"""Any sensor in, one model: a scan of any LiDAR geometry as the model's canonical range image.

The shipped checkpoint takes the HDL-64E projection (64 x 900, +3 to -25 deg, evenly spaced rows). A scan
of exactly the canonical geometry is projected as it always was (``range_image(points, sensor)``). Any
other geometry is projected with its own rows and columns first (every beam on its own row), then resampled:

* rows by elevation: a canonical row takes the sensor row whose elevation band contains the canonical
  row's centre elevation, so a surface seen at elevation e lands on the same canonical row whatever the
  sensor; canonical rows outside the sensor's vertical field of view stay empty. A 32-beam sensor fills
  each canonical row from the nearest of its beams (about three canonical rows per HDL-32E beam).
* columns by azimuth: a canonical column takes the closest return among the sensor columns whose centres
  fall inside it (1024 or 2048 columns into 900); a canonical column that no sensor column centre falls
  in (a sensor with fewer columns) takes the sensor column under its own centre.

The resampled image keeps the conventions of ``model.range_image`` (empty pixels ``INVALID_RANGE``).
"""

from __future__ import annotations

import numpy as np

from model.range_image import INVALID_RANGE, LidarSpec, range_image

# Largest sensor image that callers should resample (pixels): 4x an OS1-128 at 2048 columns. Projecting a
# scan allocates 12 bytes per pixel, so this bounds one scan's image at ~12 MB.
MAX_SENSOR_PIXELS: int = 1 << 20


def same_geometry(a: LidarSpec, b: LidarSpec) -> bool:
    """Whether two specs make the same image: rows, columns and vertical field of view."""
    return (a.beams, a.width, a.fov_up_deg, a.fov_down_deg) == (b.beams, b.width, b.fov_up_deg,
                                                                b.fov_down_deg)


def shares_rows(sensor: LidarSpec, canonical: LidarSpec) -> bool:
    """Whether any canonical row's centre elevation lies inside the sensor's vertical field of view."""
    return bool(row_map(sensor, canonical).max() >= 0)


def row_map(sensor: LidarSpec, canonical: LidarSpec) -> np.ndarray:
    """(canonical.beams,) sensor row feeding each canonical row, -1 outside the sensor's field of view."""
    elevation = np.radians(canonical.beam_elevations_deg())
    v = np.floor(sensor.beams * (1.0 - (elevation + np.radians(sensor.fov_down_deg))
                                 / np.radians(sensor.fov_deg))).astype(np.int64)
    return np.where((v >= 0) & (v < sensor.beams), v, -1)


def resample_range_image(img: np.ndarray, sensor: LidarSpec, canonical: LidarSpec) -> np.ndarray:
    """A range image of geometry ``sensor`` resampled onto the rows and columns of ``canonical``.

    Args:
        img: (sensor.beams, sensor.width) ranges, ``INVALID_RANGE`` (or any value <= 0) where empty.
    Returns:
        (canonical.beams, canonical.width) float32.
    """
    img = np.asarray(img, dtype=np.float32)
    if img.shape != sensor.shape:
        raise ValueError(f"range image shape {img.shape} does not match the sensor {sensor.shape}")
    w_s, w_c = sensor.width, canonical.width
    # Columns: the closest valid return of the sensor columns whose centres fall in each canonical column.
    target = np.floor((np.arange(w_s) + 0.5) * w_c / w_s).astype(np.int64)
    ranges = np.where(img > 0, img, np.inf)
    cols = np.full((sensor.beams, w_c), np.inf, dtype=np.float32)
    np.minimum.at(cols, (slice(None), target), ranges)
    uncovered = np.setdiff1d(np.arange(w_c), target)
    if len(uncovered):
        source = np.floor((uncovered + 0.5) * w_s / w_c).astype(np.int64)
        cols[:, uncovered] = ranges[:, source]
    cols = np.where(np.isfinite(cols), cols, INVALID_RANGE).astype(np.float32)
    # Rows: each canonical row from the sensor row whose elevation band holds its centre.
    rows = row_map(sensor, canonical)
    out = np.full(canonical.shape, INVALID_RANGE, dtype=np.float32)
    inside = rows >= 0
    out[inside] = cols[rows[inside]]
    return out


def canonical_range_image(points: np.ndarray, sensor: LidarSpec, canonical: LidarSpec) -> np.ndarray:
    """The model's input for a scan of ``sensor``: exactly ``range_image(points, sensor)`` when the sensor
    has the canonical geometry, else that image resampled onto the canonical rows and columns."""
    img = range_image(points, sensor)
    if same_geometry(sensor, canonical):
        return img
    return resample_range_image(img, sensor, canonical)
