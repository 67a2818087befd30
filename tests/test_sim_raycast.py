"""Exact ray casting: known hits worked out by hand, culling against brute force, yaw = column roll."""

import math

import numpy as np
import pytest

from model.range_image import PRESETS, project
from sim.raycast import (
    NO_HIT,
    RayPattern,
    _hit_boxes,
    _hit_cylinders,
    _hit_ground,
    _hit_spheroids,
    cast,
    to_sensor_frame,
)
from sim.scene import Ground, PrimitiveBuilder

FAR_GROUND = Ground(-1e6, 0.0, 0.0, 0)  # never within range


def _single_ray_pattern(azimuth_deg: float, elevation_deg: float) -> RayPattern:
    """One beam, one column (its centre azimuth is pi * (1 - 2 * 0.5 / 1) = 0), offset to the azimuth."""
    offset = math.radians(azimuth_deg)
    return RayPattern(np.array([math.radians(elevation_deg)]), np.array([offset]), 1)


def _cast_one(builder: PrimitiveBuilder, azimuth_deg: float, elevation_deg: float,
              ground: Ground = FAR_GROUND, x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0):
    scene = builder.scene(ground)
    return cast(scene, _single_ray_pattern(azimuth_deg, elevation_deg), x, y, z, yaw, max_range=200.0)


def test_ray_hits_box_face_at_known_range():
    b = PrimitiveBuilder()
    b.box(10.0, 0.0, -1.0, 1.0, 1.0, 2.0, 0.0, material=4)  # near face at x = 9
    hits = _cast_one(b, 0.0, 0.0)
    assert hits.t[0] == pytest.approx(9.0, abs=1e-9)
    assert hits.cos_incidence[0] == pytest.approx(1.0, abs=1e-9)
    assert hits.material[0] == 4
    assert hits.obj[0] == -1


def test_ray_hits_rotated_box_and_obliquely():
    b = PrimitiveBuilder()
    # A 2 x 4 box yawed by 90 deg: its half extent along world x is hy = 2, so the face is at x = 8.
    b.box(10.0, 0.0, -1.0, 1.0, 1.0, 2.0, math.pi / 2, material=1)
    assert _cast_one(b, 0.0, 0.0).t[0] == pytest.approx(8.0, abs=1e-9)
    # A ray 30 deg to the left meets the plane x = 8 at 8 / cos(30 deg), y = 8 tan 30 = 4.62 > 1: miss.
    assert _cast_one(b, 30.0, 0.0).t[0] == NO_HIT
    # 5 deg: y = 0.70 < 1, hit on the face at 8 / cos(5 deg) with incidence cosine cos(5 deg).
    hits = _cast_one(b, 5.0, 0.0)
    assert hits.t[0] == pytest.approx(8.0 / math.cos(math.radians(5.0)), abs=1e-9)
    assert hits.cos_incidence[0] == pytest.approx(math.cos(math.radians(5.0)), abs=1e-9)


def test_sensor_pose_moves_the_hit():
    b = PrimitiveBuilder()
    b.box(10.0, 0.0, -1.0, 1.0, 1.0, 2.0, 0.0, material=4)
    # Sensor at (3, 0.5) facing +x: the face is 6 m ahead. Facing +y from (10, -7): face y = -2 at 5 m.
    assert _cast_one(b, 0.0, 0.0, x=3.0, y=0.5).t[0] == pytest.approx(6.0, abs=1e-9)
    assert _cast_one(b, 0.0, 0.0, x=10.0, y=-7.0, yaw=math.pi / 2).t[0] == pytest.approx(5.0, abs=1e-9)
    # Above the box top (z1 = 1) nothing is hit; looking down from z = 3 at 45 deg hits the top at 2 * sqrt 2.
    assert _cast_one(b, 0.0, 0.0, x=3.0, z=3.0).t[0] == NO_HIT
    assert _cast_one(b, 0.0, -45.0, x=7.0, z=3.0).t[0] == pytest.approx(2 * math.sqrt(2), abs=1e-9)


def test_cylinder_spheroid_and_ground_known_ranges():
    b = PrimitiveBuilder()
    b.cylinder(0.0, 5.0, -2.0, 2.0, 0.5, material=2)
    b.spheroid(-10.0, 0.0, 0.0, 2.0, 1.0, material=3)
    assert _cast_one(b, 90.0, 0.0).t[0] == pytest.approx(4.5, abs=1e-9)
    assert _cast_one(b, 180.0, 0.0).t[0] == pytest.approx(8.0, abs=1e-9)
    # (x + 10)^2 / 4 + z^2 = 1 along x = -t cos e, z = t sin e: at e = 10 deg the discriminant is
    # 24.25 - 26.17 < 0 (a miss); at e = 5 deg it is positive and the hit lies on the surface.
    assert _cast_one(b, 180.0, 10.0).t[0] == NO_HIT
    t = _cast_one(b, 180.0, 5.0).t[0]
    e = math.radians(5.0)
    # (x + 10)^2 / 4 + z^2 = 1 with x = -t cos e, z = t sin e.
    assert (10 - t * math.cos(e)) ** 2 / 4 + (t * math.sin(e)) ** 2 == pytest.approx(1.0, abs=1e-9)
    # Top cap of a short bollard seen from above: sensor z = 2, cap at z = 1, 45 deg down -> 1 * sqrt 2.
    c = PrimitiveBuilder()
    c.cylinder(1.0, 0.0, 0.0, 1.0, 0.3, material=2)
    hit = _cast_one(c, 0.0, -45.0, z=2.0)
    assert hit.t[0] == pytest.approx(math.sqrt(2), abs=1e-9)
    assert hit.cos_incidence[0] == pytest.approx(math.sin(math.radians(45)), abs=1e-9)
    # Flat ground 1.73 m below the sensor, ray 45 deg down: t = 1.73 * sqrt 2, incidence cos 45 deg.
    hits = _cast_one(PrimitiveBuilder(), 0.0, -45.0, ground=Ground(0.0, 0.0, 0.0, 7), z=1.73)
    assert hits.t[0] == pytest.approx(1.73 * math.sqrt(2), abs=1e-9)
    assert hits.material[0] == 7


def test_nearest_hit_wins_and_max_range_clips():
    b = PrimitiveBuilder()
    b.box(20.0, 0.0, -1.0, 1.0, 1.0, 1.0, 0.0, material=1)
    b.box(10.0, 0.0, -1.0, 1.0, 1.0, 1.0, 0.0, material=2, obj=5)
    hits = _cast_one(b, 0.0, 0.0)
    assert hits.t[0] == pytest.approx(9.0)
    assert hits.material[0] == 2 and hits.obj[0] == 5
    pattern = _single_ray_pattern(0.0, 0.0)
    assert cast(b.scene(FAR_GROUND), pattern, 0, 0, 0, 0, max_range=8.0).t[0] == NO_HIT


def _random_scene(seed: int):
    rng = np.random.default_rng(seed)
    b = PrimitiveBuilder()
    for _ in range(40):
        x, y = rng.uniform(-30, 30, 2)
        b.box(x, y, rng.uniform(-3, 0), rng.uniform(0, 5), rng.uniform(0.2, 5), rng.uniform(0.2, 5),
              rng.uniform(-3, 3), 1)
        x, y = rng.uniform(-30, 30, 2)
        b.cylinder(x, y, -2.0, rng.uniform(-1.5, 4), rng.uniform(0.1, 1), 2)
        x, y = rng.uniform(-30, 30, 2)
        b.spheroid(x, y, rng.uniform(-1, 4), rng.uniform(0.5, 3), rng.uniform(0.5, 3), 3)
    return b.scene(Ground(-1.7, 0.02, -0.01, 0))


def _rot(axis: int, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    i, j = [k for k in range(3) if k != axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


@pytest.mark.parametrize("tilt", [None, _rot(1, 0.03) @ _rot(0, -0.02), _rot(1, -0.05) @ _rot(0, 0.04)])
def test_culling_matches_brute_force(tilt):
    """Every (primitive, ray) pair intersected without culling gives exactly the same nearest hits."""
    scene = _random_scene(0)
    rng = np.random.default_rng(1)
    pattern = RayPattern(np.radians(np.linspace(2, -24, 16)), rng.uniform(-0.004, 0.004, 16), 240)
    x, y, z, yaw = 0.5, 0.2, 0.1, 0.7
    hits = cast(scene, pattern, x, y, z, yaw, max_range=100.0, tilt=tilt)
    dirs = pattern.directions() if tilt is None else pattern.directions() @ tilt.T
    local, rot = to_sensor_frame(scene, x, y, z, yaw)
    best, _, _ = _hit_ground(scene.ground, dirs, (x, y, z), rot)
    for prims, hitter in zip(local.kinds(), (_hit_boxes, _hit_cylinders, _hit_spheroids), strict=True):
        for k in range(len(prims)):
            t, _ = hitter(np.repeat(prims.params[k:k + 1], len(dirs), axis=0), dirs)
            best = np.minimum(best, t)
    best = np.where(best <= 100.0, best, NO_HIT)
    assert np.isfinite(hits.t).sum() > 0.5 * len(dirs)
    np.testing.assert_array_equal(np.isfinite(hits.t), np.isfinite(best))
    np.testing.assert_allclose(hits.t[np.isfinite(best)], best[np.isfinite(best)], rtol=0, atol=1e-12)


@pytest.mark.parametrize("k", [1, 7, -30, 450])
def test_rotating_the_sensor_by_k_columns_rolls_the_range_image(k):
    """Yawing the sensor by +k columns (ccw) turns the world by -k in its frame: the image rolls by +k."""
    spec = PRESETS["HDL-64E"]
    scene = _random_scene(2)
    pattern = RayPattern(np.radians(spec.beam_elevations_deg()), np.zeros(spec.beams), spec.width)
    dirs = pattern.directions()
    yaw0 = 0.3
    images = []
    for yaw in (yaw0, yaw0 + k * 2 * math.pi / spec.width):
        hits = cast(scene, pattern, 1.0, -2.0, 0.0, yaw, max_range=spec.max_range, dirs=dirs)
        ok = np.isfinite(hits.t)
        images.append(project(dirs[ok] * hits.t[ok, None], spec).range)
    assert (images[0] > 0).mean() > 0.5
    np.testing.assert_allclose(images[1], np.roll(images[0], k, axis=1), atol=1e-4)


def test_ray_pattern_validates():
    with pytest.raises(ValueError, match="decreasing"):
        RayPattern(np.radians([-10.0, 0.0]), np.zeros(2), 10)
    with pytest.raises(ValueError, match="same length"):
        RayPattern(np.radians([0.0, -10.0]), np.zeros(3), 10)
