"""A spinning LiDAR: the ray fan of a ``LidarSpec`` preset, and what turns exact hits into a scan.

The beams sit at the preset's row centres (layout ``preset``), at the HDL-64E block layout the shipped
model was trained on (``hdl64e``) or at the sensor's published beam table (``datasheet``, see
``model.range_image.BEAM_ELEVATIONS_DEG``), with a small fixed per-beam calibration jitter in elevation
and azimuth, as real units have. A scan applies, in order: the ego vehicle's own body (rays hitting it
return nothing, as the bottom rows of a KITTI scan show), the loss of returns, range noise, and an
intensity from the surface albedo and the incidence angle.

Two loss models: ``uniform`` (a fixed share of random dropouts plus a loss growing with range) and
``power``, closer to a real receiver: a return is detected with a probability that rises with its
received power, albedo x cos(incidence) x beam gain / range^2, against the sensor's threshold (the range
at which a 10 % Lambertian target at normal incidence is seen half of the time). Dark, grazing and far
surfaces fade out first, and each beam has a fixed gain (real units have weaker and stronger lasers), so
losses cluster by surface, range and ring instead of falling like salt and pepper. Range noise grows with
range (``range_noise_std + range_noise_per_m * r``).

``realistic_sensor(preset)`` gives each preset's sensor with its datasheet figures (firings per
revolution at 10 Hz, maximum range, precision, detection range).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from model.range_image import LidarSpec, datasheet_elevations_deg, get_preset
from sim.materials import ALBEDO, DARK, POROUS
from sim.raycast import NO_HIT, Hits, RayPattern, cast
from sim.scene import Ground, PrimitiveBuilder, Scene

EGO_OBJECT: int = -2
BEAM_LAYOUTS: tuple[str, ...] = ("preset", "hdl64e", "datasheet")
DETECTION_MODELS: tuple[str, ...] = ("uniform", "power")
# Albedo of the reference target of a datasheet's detection range (10 % Lambertian).
REFERENCE_ALBEDO: float = 0.1
# Velodyne HDL-64E laser blocks: (top, bottom, count) elevations in degrees.
HDL64E_BLOCKS: tuple[tuple[float, float, int], ...] = ((2.0, -8.33, 32), (-8.83, -24.33, 32))


def beam_elevations_deg(spec: LidarSpec, layout: str) -> np.ndarray:
    """Nominal beam elevations (degrees, top first) of a beam layout for a preset."""
    if layout == "preset":
        return spec.beam_elevations_deg()
    if layout == "hdl64e":
        if spec.beams != sum(b[2] for b in HDL64E_BLOCKS):
            raise ValueError(f"the hdl64e layout has 64 beams, the preset {spec.name} has {spec.beams}")
        return np.concatenate([np.linspace(top, bottom, n) for top, bottom, n in HDL64E_BLOCKS])
    if layout == "datasheet":
        table = datasheet_elevations_deg(spec.name)
        if len(table) != spec.beams:
            raise ValueError(f"the {spec.name} beam table has {len(table)} beams, the preset {spec.beams}")
        return table
    raise ValueError(f"unknown beam layout {layout!r}; known: {', '.join(BEAM_LAYOUTS)}")



@dataclass(frozen=True)
class SensorConfig:
    """Sensor model parameters (defaults: a KITTI-like HDL-64E at 10 Hz).

    Args:
        preset: name of a ``model.range_image`` LiDAR preset (beams, vertical field of view).
        beam_layout: "preset" puts one beam on each row centre of the preset (plus jitter);
            "hdl64e" uses the real HDL-64E's two blocks of 32 lasers (+2 to -8.33 deg every 1/3 deg,
            -8.83 to -24.33 deg every 1/2 deg), which leaves some rows empty as in KITTI.
        columns: firings per revolution (rays per beam); 2000 gives 128,000 rays for 64 beams.
            "datasheet" uses the sensor's published beam table (``model.range_image.BEAM_ELEVATIONS_DEG``).
        max_range: farthest return, metres (the projection may clip closer).
        mount_height: sensor height above the ground, metres.
        range_noise_std: Gaussian range noise at zero range, metres.
        range_noise_per_m: growth of the range noise's standard deviation per metre of range.
        detection: "uniform" (``dropout`` + ``far_dropout``) or "power" (``dropout`` + received power
            against ``detection_range_10pct``, see the module docstring).
        dropout: probability that any return is lost.
        far_dropout: uniform model: extra loss probability reached at ``max_range`` (grows with
            (r/max_range)^2).
        detection_range_10pct: power model: range (m) at which a 10 % target at normal incidence is
            detected with probability 1/2.
        detection_softness: power model: width of the detection curve in natural-log units of power.
        beam_gain_spread: power model: standard deviation of the fixed per-beam log gain.
        laser_offsets: height (m, along the sensor's z axis) of each beam's laser above the optical centre,
            top beam first; empty: every ray starts at the centre. Real heads hold their lasers at a few
            heights, so a beam's apparent elevation seen from the centre shifts by ~offset / range: near
            returns climb into the rows above, which fills the empty rows of uneven beam tables only
            partly and depending on range, as in a real HDL-64E image.
        dark_grazing_cos: dark surfaces (glass, dark paint) lose returns below this incidence cosine.
        intensity_noise_std: additive intensity noise.
        intensity_floor: weaker returns read as intensity 0 (KITTI has ~10% zeros); values are
            quantised to ``intensity_step``.
        foliage_depth: mean depth (metres) a ray enters a crown before returning; foliage_pass: share
            of rays passing through a crown without a return.
        elevation_jitter_rows / azimuth_jitter_cols: fixed per-beam calibration offsets, in fractions of
            a row / a column (uniform in +-value).
        ego_length / ego_width / ego_height / ego_rear: the ego car's body around the sensor, metres
            (a box up to the bonnet line: it hides the lowest rows ahead and behind, as in KITTI).
    """

    preset: str = "HDL-64E"
    beam_layout: str = "preset"
    columns: int = 2000
    max_range: float = 100.0
    mount_height: float = 1.73
    range_noise_std: float = 0.02
    range_noise_per_m: float = 0.0
    detection: str = "uniform"
    dropout: float = 0.03
    far_dropout: float = 0.35
    detection_range_10pct: float = 50.0
    detection_softness: float = 0.35
    beam_gain_spread: float = 0.0
    laser_offsets: tuple[float, ...] = ()
    dark_grazing_cos: float = 0.35
    intensity_noise_std: float = 0.07
    intensity_floor: float = 0.1
    intensity_step: float = 0.01
    foliage_depth: float = 0.5
    foliage_pass: float = 0.25
    elevation_jitter_rows: float = 0.15
    azimuth_jitter_cols: float = 0.25
    ego_length: float = 4.6
    ego_width: float = 1.8
    ego_height: float = 0.8
    ego_rear: float = 2.4
    calibration_seed: int = 64

    def spec(self) -> LidarSpec:
        return get_preset(self.preset)

    def to_dict(self) -> dict:
        return asdict(self)


class Lidar:
    """Fires the ray fan from a pose and returns an (N, 4) float32 scan x, y, z, intensity (sensor frame)."""

    def __init__(self, config: SensorConfig) -> None:
        self.config = config
        self.spec = config.spec()
        calib = np.random.default_rng(config.calibration_seed)
        row_deg = self.spec.fov_deg / self.spec.beams
        elev = beam_elevations_deg(self.spec, config.beam_layout) + calib.uniform(-1, 1, self.spec.beams) * (
            config.elevation_jitter_rows * row_deg)
        column_rad = 2 * math.pi / config.columns
        az_off = calib.uniform(-1, 1, self.spec.beams) * config.azimuth_jitter_cols * column_rad
        # Drawn after the jitters, so that adding it left every earlier layout unchanged.
        self.beam_log_gain = calib.normal(0.0, 1.0, self.spec.beams) * config.beam_gain_spread
        if config.detection not in DETECTION_MODELS:
            raise ValueError(f"unknown detection model {config.detection!r}; "
                             f"known: {', '.join(DETECTION_MODELS)}")
        self.pattern = RayPattern(np.radians(elev), az_off, config.columns)
        self.directions = self.pattern.directions()
        offsets = np.asarray(config.laser_offsets, dtype=np.float64)
        if len(offsets) not in (0, self.spec.beams):
            raise ValueError(f"laser_offsets has {len(offsets)} values for {self.spec.beams} beams")
        self.laser_offsets = offsets if len(offsets) else np.zeros(self.spec.beams)
        # One cast per laser height: (height, ray ids, sub-pattern, its directions, ego-body ranges). The ego
        # body does not move relative to the sensor: its hits are the same in every frame.
        self._groups = []
        for dz in np.unique(self.laser_offsets):
            beams = np.nonzero(self.laser_offsets == dz)[0]
            rays = (beams[:, None] * config.columns + np.arange(config.columns)[None, :]).ravel()
            sub = RayPattern(self.pattern.elevations[beams], az_off[beams], config.columns)
            dirs = sub.directions()
            ego_t = cast_local(self._ego_scene(float(dz)), sub, dirs).t
            self._groups.append((float(dz), rays, sub, dirs, ego_t))

    def _ego_scene(self, laser_height: float = 0.0) -> Scene:
        c = self.config
        b = PrimitiveBuilder()
        # Laser frame, z = 0 at the laser (the optical centre + laser_height): the body spans from the
        # ground up to ego_height.
        centre_x = 0.5 * c.ego_length - c.ego_rear
        low = -c.mount_height - laser_height
        b.box(centre_x, 0.0, low, low + c.ego_height, 0.5 * c.ego_length, 0.5 * c.ego_width, 0.0, 0,
              obj=EGO_OBJECT)
        return b.scene(Ground(0.0, 0.0, 0.0, 0))

    def cast(self, world: Scene, x: float, y: float, z: float, yaw: float,
             movables: Scene | None = None, tilt: np.ndarray | None = None) -> Hits:
        """Exact nearest hits from each laser's origin; the ego body hides what is behind it. ``t`` is the
        range from the beam's laser (see ``laser_offsets``)."""
        n = self.pattern.n_rays
        out = Hits(np.full(n, NO_HIT), np.zeros(n), np.zeros(n, np.int16), np.full(n, -1, np.int32))
        c, s = math.cos(yaw), math.sin(yaw)
        for dz, rays, sub, dirs, ego_t in self._groups:
            up = (np.eye(3) if tilt is None else np.asarray(tilt)) @ np.array([0.0, 0.0, dz])
            ox, oy = x + c * up[0] - s * up[1], y + s * up[0] + c * up[1]
            hits = cast(world, sub, ox, oy, z + up[2], yaw, self.config.max_range, dirs, extra=movables,
                        tilt=tilt)
            hidden = ego_t < hits.t
            hits.t[hidden] = ego_t[hidden]
            hits.obj[hidden] = EGO_OBJECT
            out.t[rays], out.cos_incidence[rays] = hits.t, hits.cos_incidence
            out.material[rays], out.obj[rays] = hits.material, hits.obj
        return out

    def measure(self, hits: Hits, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Turn exact hits into a noisy scan.

        Returns:
            (points (N, 4) float32, obj (N,) int32 object id of each point, -1 for the static world).
        """
        c = self.config
        keep = np.isfinite(hits.t) & (hits.obj != EGO_OBJECT)
        n = len(hits.t)
        u = rng.random(n)
        if c.detection == "uniform":
            far = c.far_dropout * np.square(np.minimum(np.where(keep, hits.t, 0.0) / c.max_range, 1.0))
            keep &= u >= c.dropout + far
        else:
            keep &= u >= c.dropout
            keep &= rng.random(n) < self.detection_probability(hits)
        dark = DARK[hits.material] & (hits.cos_incidence < c.dark_grazing_cos)
        keep &= ~dark
        porous = POROUS[hits.material]
        keep &= ~(porous & (rng.random(n) < c.foliage_pass))
        ids = np.nonzero(keep)[0]
        sigma = c.range_noise_std + c.range_noise_per_m * hits.t[ids]
        r = hits.t[ids] + rng.normal(0.0, 1.0, len(ids)) * sigma
        r += np.where(porous[ids], rng.exponential(c.foliage_depth, len(ids)), 0.0)
        albedo = ALBEDO[hits.material[ids]]
        intensity = albedo * (0.5 + 0.5 * hits.cos_incidence[ids])
        intensity += rng.normal(0.0, c.intensity_noise_std, len(ids))
        intensity = np.where(intensity < c.intensity_floor, 0.0, np.minimum(intensity, 1.0))
        intensity = np.round(intensity / c.intensity_step) * c.intensity_step
        xyz = self.directions[ids] * r[:, None]
        xyz[:, 2] += np.repeat(self.laser_offsets, self.pattern.columns)[ids]
        points = np.concatenate([xyz, intensity[:, None]], axis=1).astype(np.float32)
        return points, hits.obj[ids]


    def detection_probability(self, hits: Hits) -> np.ndarray:
        """Power model: probability that each ray's return is detected (0 where there is no hit)."""
        c = self.config
        t = np.where(np.isfinite(hits.t), np.maximum(hits.t, 1e-3), np.inf)
        gain = np.repeat(self.beam_log_gain, self.pattern.columns)
        with np.errstate(divide="ignore"):
            log_power = (np.log(ALBEDO[hits.material] * np.maximum(hits.cos_incidence, 1e-6)) + gain
                         - 2.0 * np.log(t))
        threshold = math.log(REFERENCE_ALBEDO) - 2.0 * math.log(c.detection_range_10pct)
        z = np.clip((log_power - threshold) / c.detection_softness, -50.0, 50.0)
        return 1.0 / (1.0 + np.exp(-z))


@dataclass(frozen=True)
class Datasheet:
    """A sensor's published figures that the simulator uses (10 Hz rotation)."""

    columns: int
    max_range: float
    range_noise_std: float
    range_noise_per_m: float
    detection_range_10pct: float
    laser_offsets: tuple[float, ...] = ()


# Firings per revolution at 10 Hz, maximum range (m), range precision (1 sigma, m, plus its growth per
# metre) and the range at which a 10 % target is detected, from the documents cited at
# model.range_image.BEAM_ELEVATIONS_DEG: HDL-64E S2 0.17 deg azimuth resolution at 10 Hz, 120 m,
# < 2 cm, 50 m on 10 % targets (pavement); HDL-32E 0.16 deg, 80-100 m, 2 cm; VLP-16 0.2 deg, 100 m, 3 cm;
# OS1 (Rev 6) 1024 columns, 120 m at 80 % / ~45 m at 10 %, 1-3 cm; OS0 (Rev 6) 1024 columns, 50 m at
# 80 % / ~20 m at 10 %, 1.5-5 cm. Laser heights: the HDL-64E's per-laser calibration (its "vertical offset
# correction") puts the upper block's lasers about 0.21 m and the lower block's about 0.16 m above the
# optical centre (typical values; each unit differs); the others are taken as firing from the centre.
HDL64E_LASER_OFFSETS: tuple[float, ...] = (0.215,) * 32 + (0.16,) * 32
DATASHEETS: dict[str, Datasheet] = {
    "HDL-64E": Datasheet(2083, 120.0, 0.015, 0.0002, 50.0, HDL64E_LASER_OFFSETS),
    "HDL-32E": Datasheet(2250, 100.0, 0.015, 0.0002, 35.0),
    "VLP-16": Datasheet(1800, 100.0, 0.02, 0.0002, 35.0),
    "OS1-64": Datasheet(1024, 120.0, 0.01, 0.0003, 45.0),
    "OS1-128": Datasheet(1024, 120.0, 0.01, 0.0003, 45.0),
    "OS0-64": Datasheet(1024, 75.0, 0.015, 0.0005, 20.0),
    "OS0-128": Datasheet(1024, 75.0, 0.015, 0.0005, 20.0),
}
# The realistic sensor's loss model: a small residual of random losses, a per-beam gain spread.
REALISTIC_DROPOUT: float = 0.003
REALISTIC_BEAM_GAIN_SPREAD: float = 0.25


def realistic_sensor(preset: str, **overrides: object) -> SensorConfig:
    """A preset's sensor with its published beam table, density, range, precision and the power loss
    model (``overrides`` replace any field, e.g. ``columns=900`` for fast tests)."""
    spec = get_preset(preset)
    sheet = DATASHEETS[spec.name]
    fields = {"preset": spec.name, "beam_layout": "datasheet", "columns": sheet.columns,
              "max_range": sheet.max_range, "range_noise_std": sheet.range_noise_std,
              "range_noise_per_m": sheet.range_noise_per_m, "detection": "power",
              "dropout": REALISTIC_DROPOUT, "detection_range_10pct": sheet.detection_range_10pct,
              "beam_gain_spread": REALISTIC_BEAM_GAIN_SPREAD, "laser_offsets": sheet.laser_offsets}
    fields.update(overrides)
    return SensorConfig(**fields)  # type: ignore[arg-type]


def cast_local(scene: Scene, pattern: RayPattern, directions: np.ndarray) -> Hits:
    """Cast against primitives already in the sensor frame, ignoring the ground (the ego body)."""
    from sim.raycast import _HITTERS, _candidate_pairs

    t_best = np.full(len(directions), NO_HIT)
    for prims in scene.kinds():
        pid, rid = _candidate_pairs(prims, pattern)
        if len(pid) == 0:
            continue
        t, _ = _HITTERS[prims.fields](prims.params[pid], directions[rid])
        np.minimum.at(t_best, rid, t)
    n = len(directions)
    return Hits(t_best, np.zeros(n), np.zeros(n, np.int16), np.full(n, EGO_OBJECT, np.int32))
