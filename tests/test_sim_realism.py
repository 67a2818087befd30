"""The realistic simulator: published beam tables, power-based losses, range noise, scene detail, terrain."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from model.canonical import canonical_range_image
from model.range_image import BEAM_ELEVATIONS_DEG, PRESETS, range_image
from sim.materials import mid
from sim.movables import MovablesConfig
from sim.plan import plan_sequence, scan_frame
from sim.presets import REALISTIC_SMALL_TOWN, SMALL_TOWN, get_sim_preset
from sim.raycast import Hits
from sim.sensor import Lidar, SensorConfig, realistic_sensor
from sim.world import generate_town

HDL64E = PRESETS["HDL-64E"]
# First 300 frames of KITTI 09: 17.6 m of climb, up to 3 m away from the best plane through the poses.
HILLY = Path(__file__).resolve().parents[2] / "shared" / "data" / "trajectories" / "kitti_09"
HILLY_FRAMES = 300


def _hits(lidar: Lidar, t: float, material: str, cos: float = 1.0) -> Hits:
    n = lidar.pattern.n_rays
    return Hits(np.full(n, t), np.full(n, cos), np.full(n, mid(material), np.int16), np.full(n, -1, np.int32))


@pytest.mark.parametrize("name", list(BEAM_ELEVATIONS_DEG))
def test_the_datasheet_layout_fires_the_published_beams(name):
    lidar = Lidar(realistic_sensor(name, columns=8, elevation_jitter_rows=0.0))
    np.testing.assert_allclose(np.degrees(lidar.pattern.elevations), BEAM_ELEVATIONS_DEG[name], atol=1e-9)


def test_power_detection_fades_with_range_darkness_and_grazing_and_differs_by_beam():
    lidar = Lidar(realistic_sensor("HDL-64E", columns=4))
    p = {t: lidar.detection_probability(_hits(lidar, t, "asphalt")).mean() for t in (5.0, 40.0, 90.0, 150.0)}
    assert p[5.0] > 0.95 and p[5.0] > p[40.0] > p[90.0] > p[150.0] and p[150.0] < 0.2
    assert lidar.detection_probability(_hits(lidar, 40.0, "car_glass")).mean() < p[40.0]
    assert lidar.detection_probability(_hits(lidar, 40.0, "asphalt", cos=0.1)).mean() < p[40.0]
    per_beam = lidar.detection_probability(_hits(lidar, 95.0, "asphalt")).reshape(HDL64E.beams, -1)[:, 0]
    assert per_beam.max() - per_beam.min() > 0.3  # fixed per-beam gains: weak and strong lasers
    with pytest.raises(ValueError, match="detection model"):
        Lidar(SensorConfig(detection="magic", columns=4))


def test_range_noise_grows_with_range():
    lidar = Lidar(realistic_sensor("HDL-64E", columns=200, laser_offsets=()))
    rng = np.random.default_rng(0)
    spread = {}
    for t in (10.0, 80.0):
        points, _ = lidar.measure(_hits(lidar, t, "sign"), rng)
        spread[t] = float(np.std(np.linalg.norm(points[:, :3], axis=1) - t))
    cfg = lidar.config
    sigma = {t: cfg.range_noise_std + t * cfg.range_noise_per_m for t in (10.0, 80.0)}
    want = sigma[80.0] / sigma[10.0]
    assert spread[80.0] / spread[10.0] == pytest.approx(want, rel=0.1)


def test_realistic_town_has_irregular_facades_crown_clusters_and_bushes():
    plain, real = generate_town(SMALL_TOWN, 5).scene, generate_town(REALISTIC_SMALL_TOWN, 5).scene
    foliage = real.spheroids.material == mid("foliage")
    low = real.spheroids.col("cz") - real.spheroids.col("rz") < 0.6 + real.ground.height(
        real.spheroids.col("cx"), real.spheroids.col("cy"))
    assert (foliage & low).sum() > 50  # bushes resting on the ground
    assert foliage.sum() > 2 * (plain.spheroids.material == mid("foliage")).sum()  # crowns as clusters
    # Balconies: thin concrete slabs hanging above the ground.
    height = real.boxes.col("z1") - real.boxes.col("z0")
    slab = (real.boxes.material == mid("concrete_wall")) & (height == 1.0)
    assert slab.sum() > 20
    assert len(real.boxes) > 1.5 * len(plain.boxes)


def test_a_realistic_hdl64e_scan_has_the_real_rows_and_density():
    cfg = get_sim_preset("tiny_real")[0]
    plan = plan_sequence(cfg, 0)
    lidar = Lidar(cfg.sensor)
    points, _ = scan_frame(plan, lidar, 5)
    assert 0.6 * lidar.pattern.n_rays < len(points) < lidar.pattern.n_rays
    img = canonical_range_image(points, HDL64E, HDL64E)
    empty_rows = int(((img > 0).mean(axis=1) < 0.05).sum())
    assert 2 <= empty_rows <= 12  # the published beams leave rows of the evenly spaced image empty
    assert 0.6 < (img > 0).mean() < 0.95


def test_an_os0_scan_reaches_the_model_input_on_the_rows_of_its_beams():
    cfg = replace(get_sim_preset("tiny_real")[0], sensor=realistic_sensor("OS0-64", columns=512))
    plan = plan_sequence(cfg, 0)
    points, _ = scan_frame(plan, Lidar(cfg.sensor), 5)
    img = canonical_range_image(points, PRESETS["OS0-64"], HDL64E)
    assert img.shape == HDL64E.shape and not np.isnan(img).any()
    # Not stripes: each OS0 beam feeds the canonical rows of its elevation, so every row gets returns.
    assert ((img > 0).mean(axis=1) > 0.1).all()
    striped = range_image(points, HDL64E)  # the points projected straight into the HDL-64E rows
    assert (img > 0).mean() > 2 * (striped > 0).mean()


@pytest.mark.skipif(not (HILLY / "poses.txt").is_file(),
                    reason="the real KITTI trajectories live in ../shared, absent here")
def test_terrain_follows_a_hilly_real_trajectory():
    """On a route that climbs 17.6 m, every frame has a full scan and the ground one mount height below."""
    from model.datasets import read_kitti_poses
    from sim.external import plan_external

    poses = read_kitti_poses(HILLY / "poses.txt", HILLY / "calib.txt")[:HILLY_FRAMES]
    assert np.ptp(poses[:, 2, 3]) > 15
    cfg = replace(get_sim_preset("tiny")[0], movables=MovablesConfig(density=0.0))
    plan = plan_external(poses, cfg, 0)
    ground = plan.town.scene.ground
    mount = cfg.sensor.mount_height
    below = poses[:, :3, 3] - mount * poses[:, :3, 2]
    heights = np.asarray(ground.height(below[:, 0], below[:, 1]))
    assert np.abs(heights - below[:, 2]).max() < 0.05
    lidar = Lidar(cfg.sensor)
    for i in range(0, HILLY_FRAMES, 50):
        points, _ = scan_frame(plan, lidar, i)
        assert len(points) > 0.6 * lidar.pattern.n_rays, i
        # The road just ahead of and behind the car (sensor frame) lies one mount height down.
        x, y = np.abs(points[:, 0]), np.abs(points[:, 1])
        lane = points[(y < 1.0) & (x > 4.0) & (x < 8.0)]
        assert len(lane) > 500, i
        assert abs(float(np.median(lane[:, 2])) + mount) < 0.1, i


def test_beams_fire_from_their_lasers_heights():
    """With laser offsets, a wall's returns lie on each beam's elevation seen from its own laser."""
    from sim.scene import Ground, PrimitiveBuilder

    b = PrimitiveBuilder()
    b.box(10.5, 0.0, -5.0, 20.0, 0.5, 30.0, 0.0, mid("plaster"))  # a wall whose face is at x = 10
    wall = b.scene(Ground(-100.0, 0.0, 0.0, mid("asphalt")))
    cfg = realistic_sensor("VLP-16", columns=360, elevation_jitter_rows=0.0, azimuth_jitter_cols=0.0,
                           laser_offsets=(0.15,) * 16, range_noise_std=0.0, range_noise_per_m=0.0)
    lidar = Lidar(cfg)
    points, _ = lidar.measure(lidar.cast(wall, 0.0, 0.0, 0.0, 0.0), np.random.default_rng(0))
    face = points[(np.abs(points[:, 0] - 10.0) < 1e-6) & (np.abs(points[:, 1]) < 3.0)]
    assert len(face) > 100
    rho = np.hypot(face[:, 0], face[:, 1])
    from_laser = np.degrees(np.arctan2(face[:, 2] - 0.15, rho))
    beams = np.array(BEAM_ELEVATIONS_DEG["VLP-16"])
    assert np.abs(from_laser[:, None] - beams[None, :]).min(axis=1).max() < 1e-3
    from_centre = np.degrees(np.arctan2(face[:, 2], rho))
    assert np.abs(from_centre[:, None] - beams[None, :]).min(axis=1).min() > 0.5  # near: rows shift up
