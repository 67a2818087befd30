"""Training augmentations of canonical range images: what a real scan does that a simulated one may not.

Each one is drawn independently for every image of a batch from the training sampler's generator (so a
resumed run continues the same stream) and leaves the overlap labels as they are (``Augmenter.apply`` also
returns where each translated image is seen from, for ``TrainConfig.translate_labels``); all off, nothing is
drawn and the images pass through untouched. Order: sensor, translation, occlusion, row dropout, range noise.

* **sensor randomisation** (``sensor_share``): the scan as another LiDAR would have taken it. Each beam of
  the sensor's published elevation table (``model.range_image.BEAM_ELEVATIONS_DEG``) reads the canonical
  row its elevation falls in (the nearest edge row for a beam outside the canonical field of view), at the
  sensor's column azimuths, into the sensor's own image row; that image goes through
  ``model.canonical.resample_range_image`` exactly as a real scan of that sensor does in the service.
  The HDL-64E table on the canonical image itself leaves the rows its unevenly spaced beams skip empty; a
  VLP-16 fills each canonical row from the nearest of 16 beams within +-15 deg and none beyond.
* **translation** (``translate_m``): the image back-projected to points at its pixel centres (as
  ``model.range_image.unproject`` does), shifted horizontally by up to ``translate_m`` (uniform in the
  disk) and projected again. The cache keeps range images, not the scans' points, so near surfaces thin out
  (pixel-centre points spread apart) where a real shifted scan would be dense; keep it to a metre or two.
* **occlusion** (``occlusion_share``): an azimuth wedge of up to ``occlusion_max_deg``, either blanked (an
  ego-vehicle blind spot or a mount) or covered by a vertical surface 2-8 m away from the ground up to
  ``OCCLUDER_TOP_M`` (a vehicle alongside).
* **row dropout** (``row_dropout``): every row blanked with this probability (beams that return nothing,
  uneven beams leaving canonical rows empty).
* **range noise** (``range_noise_m``): Gaussian noise of this standard deviation on every valid range.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from model.canonical import resample_range_image, same_geometry
from model.range_image import (
    INVALID_RANGE,
    LidarSpec,
    datasheet_elevations_deg,
    get_preset,
    pixel_coordinates,
)

RANDOM_SENSORS: tuple[str, ...] = ("HDL-64E", "HDL-32E", "VLP-16", "OS1-64", "OS0-64")
MOUNT_HEIGHT_M: float = 1.73  # KITTI's sensor above the road: where the ground under an occluder is
OCCLUDER_TOP_M: float = -0.2  # a vehicle's roof, relative to the sensor (about 1.5 m above the road)
OCCLUDER_DISTANCE_M: tuple[float, float] = (2.0, 8.0)
MAX_WEDGE_DEG: float = 120.0  # a flat occluder facing the sensor covers well under 180 deg


@dataclass(frozen=True)
class AugmentConfig:
    """Augmentation strengths; the defaults are all off (see the module docstring for each)."""

    row_dropout: float = 0.0
    translate_m: float = 0.0
    occlusion_share: float = 0.0
    occlusion_max_deg: float = 45.0
    range_noise_m: float = 0.0
    sensor_share: float = 0.0
    sensors: tuple[str, ...] = field(default=RANDOM_SENSORS)

    def __post_init__(self) -> None:
        object.__setattr__(self, "sensors", tuple(self.sensors))
        for name in ("row_dropout", "occlusion_share", "sensor_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.translate_m < 0 or self.range_noise_m < 0 or not 0 < self.occlusion_max_deg <= MAX_WEDGE_DEG:
            raise ValueError(f"need translate_m >= 0, range_noise_m >= 0 and 0 < occlusion_max_deg <= "
                             f"{MAX_WEDGE_DEG}")
        if self.sensor_share > 0:
            if not self.sensors:
                raise ValueError("sensor_share > 0 needs at least one sensor")
            for name in self.sensors:  # KeyError now, not at the first batch
                get_preset(name)
                datasheet_elevations_deg(name)

    @property
    def active(self) -> bool:
        return any((self.row_dropout, self.translate_m, self.occlusion_share, self.range_noise_m,
                    self.sensor_share))


def _rows_of(elevation_deg: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """Image rows of elevations (the projection's formula, ``model.range_image.pixel_coordinates``)."""
    fov = math.radians(spec.fov_deg)
    return np.floor(spec.beams * (1.0 - (np.radians(elevation_deg) + math.radians(spec.fov_down_deg))
                                  / fov)).astype(np.int64)


@dataclass(frozen=True)
class SensorView:
    """How one sensor samples a canonical image: per beam its source (canonical) and target (sensor) row,
    per sensor column its canonical source column."""

    spec: LidarSpec
    source_rows: np.ndarray
    target_rows: np.ndarray
    source_cols: np.ndarray

    @classmethod
    def build(cls, name: str, canonical: LidarSpec) -> SensorView:
        spec = get_preset(name)
        table = datasheet_elevations_deg(name)
        source = np.clip(_rows_of(table, canonical), 0, canonical.beams - 1)
        target = _rows_of(table, spec)
        inside = (target >= 0) & (target < spec.beams)
        az = spec.column_azimuths_rad()
        cols = np.floor(0.5 * canonical.width * (1.0 - az / math.pi)).astype(np.int64) % canonical.width
        return cls(spec, source[inside], target[inside], cols)

    def apply(self, img: np.ndarray, canonical: LidarSpec) -> np.ndarray:
        """The canonical input a scan of this sensor would give, sampled from canonical image ``img``."""
        ranges = np.where(img > 0, img, np.inf)[self.source_rows][:, self.source_cols]
        ranges[(ranges < self.spec.min_range) | (ranges > self.spec.max_range)] = np.inf
        sensor = np.full(self.spec.shape, np.inf, dtype=np.float32)
        np.minimum.at(sensor, self.target_rows, ranges)  # two beams on one row: the closest return wins
        sensor = np.where(np.isfinite(sensor), sensor, INVALID_RANGE).astype(np.float32)
        if same_geometry(self.spec, canonical):
            return sensor
        return resample_range_image(sensor, self.spec, canonical)


@functools.lru_cache(maxsize=8)
def pixel_directions(spec: LidarSpec) -> np.ndarray:
    """(h * w, 3) unit vectors through the pixel centres, row-major (``unproject``'s directions)."""
    pitch = np.radians(spec.beam_elevations_deg())[:, None]
    yaw = spec.column_azimuths_rad()[None, :]
    pitch, yaw = np.broadcast_arrays(pitch, yaw)
    dirs = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    dirs = dirs.reshape(-1, 3)
    dirs.setflags(write=False)
    return dirs


def shifted(img: np.ndarray, spec: LidarSpec, dx: float, dy: float) -> np.ndarray:
    """The image as seen from ``(dx, dy)`` metres away: pixel-centre points re-projected.

    The ranges of ``range_image(points, spec)`` (closest point per pixel, the same range limits), by an
    unbuffered minimum instead of its sort: several times faster, and the indices are not needed here."""
    flat_img = np.asarray(img, dtype=np.float64).reshape(-1)
    pix = np.nonzero(flat_img > 0)[0]
    xyz = flat_img[pix, None] * pixel_directions(spec)[pix]  # unproject's points, directions cached
    xyz[:, 0] -= dx
    xyz[:, 1] -= dy
    v, u, r = pixel_coordinates(xyz, spec)
    keep = (r >= spec.min_range) & (r <= spec.max_range) & (v >= 0) & (v < spec.beams)
    flat = np.full(spec.beams * spec.width, np.inf)
    np.minimum.at(flat, v[keep] * spec.width + u[keep], r[keep])
    return np.where(np.isfinite(flat), flat, INVALID_RANGE).astype(np.float32).reshape(spec.shape)


class Augmenter:
    """Applies an ``AugmentConfig`` to batches of canonical range images of geometry ``spec``."""

    def __init__(self, config: AugmentConfig, spec: LidarSpec) -> None:
        self.config = config
        self.spec = spec
        self.views = [SensorView.build(n, spec) for n in config.sensors] if config.sensor_share > 0 else []
        self._elevation = np.radians(spec.beam_elevations_deg())
        self._azimuth = spec.column_azimuths_rad()

    def __call__(self, images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(B, h, w) float32 images -> augmented copies (the input is not modified)."""
        return self.apply(images, rng)[0]

    def apply(self, images: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """(B, h, w) images -> (augmented copies, (B, 2) viewpoints): each copy is seen from its viewpoint,
        metres in the image's own frame (x ahead, y left), (0, 0) where it was not translated."""
        if not self.config.active:
            return images, np.zeros((len(images), 2))
        pairs = [self.one_with_viewpoint(img, rng) for img in images]
        return (np.stack([img for img, _ in pairs]).astype(np.float32),
                np.array([viewpoint for _, viewpoint in pairs], dtype=np.float64).reshape(-1, 2))

    def one(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.one_with_viewpoint(img, rng)[0]

    def one_with_viewpoint(self, img: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        c = self.config
        out = np.array(img, dtype=np.float32)
        viewpoint = np.zeros(2)
        if c.sensor_share and rng.random() < c.sensor_share:
            out = self.views[int(rng.integers(len(self.views)))].apply(out, self.spec)
        if c.translate_m:
            radius = c.translate_m * math.sqrt(rng.random())
            angle = rng.uniform(0.0, 2.0 * math.pi)
            viewpoint = np.array([radius * math.cos(angle), radius * math.sin(angle)])
            out = shifted(out, self.spec, *viewpoint)
        if c.occlusion_share and rng.random() < c.occlusion_share:
            out = self.occlude(out, rng)
        if c.row_dropout:
            out[rng.random(out.shape[0]) < c.row_dropout] = INVALID_RANGE
        if c.range_noise_m:
            valid = out > 0
            noisy = out + rng.normal(0.0, c.range_noise_m, out.shape).astype(np.float32)
            out = np.where(valid, np.maximum(noisy, self.spec.min_range), out).astype(np.float32)
        return out, viewpoint

    def occlude(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        width = math.radians(rng.uniform(0.0, self.config.occlusion_max_deg))
        centre = rng.uniform(-math.pi, math.pi)
        offset = np.angle(np.exp(1j * (self._azimuth - centre)))
        cols = np.abs(offset) <= width / 2
        out = img.copy()
        if rng.random() < 0.5:  # blind spot
            out[:, cols] = INVALID_RANGE
            return out
        distance = rng.uniform(*OCCLUDER_DISTANCE_M)  # a vertical surface facing the sensor
        el = self._elevation[:, None]
        r = distance / (np.cos(el) * np.cos(offset[cols])[None, :])
        z = r * np.sin(el)
        hit = (z >= -MOUNT_HEIGHT_M) & (z <= OCCLUDER_TOP_M)
        region = out[:, cols]
        nearer = hit & ((region <= 0) | (r < region))
        region[nearer] = r[nearer]
        out[:, cols] = region
        return out
