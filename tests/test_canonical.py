"""Any sensor in, one model: every geometry reaches the model's canonical HDL-64E 64x900 input."""

import math

import numpy as np
import pytest

from model.canonical import canonical_range_image, resample_range_image, row_map, same_geometry, shares_rows
from model.range_image import BEAM_ELEVATIONS_DEG, PRESETS, LidarSpec, range_image

CANONICAL = PRESETS["HDL-64E"]
# The presets and their other column counts (Ouster 512 / 2048 modes).
OS1, OS0 = PRESETS["OS1-64"], PRESETS["OS0-128"]
SENSORS = [*PRESETS.values(),
           LidarSpec("OS1-64x2048", 64, 2048, OS1.fov_up_deg, OS1.fov_down_deg, 120.0),
           LidarSpec("OS0-128x2048", 128, 2048, OS0.fov_up_deg, OS0.fov_down_deg, 100.0),
           LidarSpec("OS1-64x512", 64, 512, OS1.fov_up_deg, OS1.fov_down_deg, 120.0)]


def _ring_scan(elevations_deg: np.ndarray, columns: int, seed: int = 0) -> np.ndarray:
    """One return per (beam, firing) at ranges that vary with azimuth: a sensor's full sweep."""
    rng = np.random.default_rng(seed)
    az = math.pi * (1.0 - 2.0 * (np.arange(columns) + 0.5) / columns)
    el = np.radians(np.asarray(elevations_deg))[:, None]
    r = 15.0 + 5.0 * np.sin(3.0 * az)[None, :] + rng.uniform(0, 0.1, (len(el), columns))
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el) + 0 * az], -1)
    intensity = rng.uniform(0, 1, (pts.size // 3, 1))
    return np.concatenate([pts.reshape(-1, 3), intensity], axis=1).astype(np.float32)


def _scene_scan(n: int = 60_000, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(-math.pi, math.pi, n)
    el = np.radians(rng.uniform(-50, 50, n))
    r = rng.uniform(2, 70, n)
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                     rng.uniform(0, 1, n)], 1).astype(np.float32)


def test_hdl64e_input_is_exactly_the_projection_the_model_always_had():
    pts = _scene_scan()
    same = canonical_range_image(pts, CANONICAL, CANONICAL)
    np.testing.assert_array_equal(same, range_image(pts, CANONICAL))
    assert same_geometry(CANONICAL, LidarSpec("custom", 64, 900, 3.0, 25.0, 120.0))
    assert not same_geometry(CANONICAL, PRESETS["OS0-64"])


@pytest.mark.parametrize("sensor", SENSORS, ids=lambda s: s.name)
def test_every_sensor_gives_the_canonical_shape_without_nan(sensor):
    img = canonical_range_image(_ring_scan(sensor.beam_elevations_deg(), sensor.width), sensor, CANONICAL)
    assert img.shape == CANONICAL.shape and img.dtype == np.float32
    assert not np.isnan(img).any()
    valid = img > 0
    assert np.all(img[~valid] == -1.0)
    # Every canonical row inside the sensor's field of view is filled all the way round (a full sweep).
    inside = row_map(sensor, CANONICAL) >= 0
    assert inside.any()
    assert valid[inside].all() and not valid[~inside].any()


@pytest.mark.parametrize("name", [n for n in PRESETS if n != "HDL-64E"])
def test_evenly_spaced_presets_have_a_row_centred_on_each_published_beam(name):
    np.testing.assert_allclose(PRESETS[name].beam_elevations_deg(), BEAM_ELEVATIONS_DEG[name], atol=1e-3)


def test_the_hdl64e_table_is_two_blocks_and_leaves_canonical_rows_empty():
    table = np.array(BEAM_ELEVATIONS_DEG["HDL-64E"])
    assert table[0] == 2.0 and table[-1] == pytest.approx(-24.87)
    steps = -np.diff(table)
    assert np.allclose(steps[:31], steps[0]) and np.allclose(steps[32:], steps[-1]) and steps[-1] > steps[0]
    img = canonical_range_image(_ring_scan(table, 2000), CANONICAL, CANONICAL)
    empty = ~(img > 0).any(axis=1)
    assert 2 <= empty.sum() <= 12  # the rows above +2 deg and some between the lower block's beams


def test_a_32_beam_scan_lands_on_the_canonical_rows_of_its_elevation():
    sensor = PRESETS["HDL-32E"]
    beams = np.array(BEAM_ELEVATIONS_DEG["HDL-32E"])
    spacing = beams[0] - beams[1]
    rows_el = CANONICAL.beam_elevations_deg()
    seen_by_some_beam = np.zeros(CANONICAL.beams, dtype=bool)
    for beam in beams:
        img = canonical_range_image(_ring_scan(np.array([beam]), sensor.width), sensor, CANONICAL)
        rows = np.nonzero((img > 0).any(axis=1))[0]
        want = np.nonzero(np.abs(rows_el - beam) < 0.5 * spacing)[0]
        np.testing.assert_array_equal(rows, want)
        assert not (rows.size and seen_by_some_beam[rows].any())  # each canonical row from one beam only
        seen_by_some_beam[rows] = True
    # The beams above +3 deg fall outside the canonical image, the rest cover it from top to bottom.
    assert seen_by_some_beam.all()
    assert (beams > CANONICAL.fov_up_deg + 0.5 * spacing).sum() == 6


def test_columns_resample_by_azimuth_and_keep_the_closest_return():
    wide = LidarSpec("w", 4, 2048, 10.0, 10.0, 100.0)
    img = np.full(wide.shape, -1.0, dtype=np.float32)
    # Sensor columns 100 and 101 have their centres in canonical column 44, column 102 in column 45.
    img[1, 100], img[1, 101], img[1, 102] = 9.0, 7.0, 8.0
    out = resample_range_image(img, wide, CANONICAL)
    assert set(np.argwhere(out > 0)[:, 1].tolist()) == {44, 45}
    assert set(out[:, 44][out[:, 44] > 0].tolist()) == {7.0}
    assert set(out[:, 45][out[:, 45] > 0].tolist()) == {8.0}
    # A sensor with fewer columns than the canonical image still fills every canonical column of a full ring.
    narrow = LidarSpec("n", 4, 300, 10.0, 10.0, 100.0)
    ring = np.full(narrow.shape, 12.0, dtype=np.float32)
    assert (resample_range_image(ring, narrow, CANONICAL)[row_map(narrow, CANONICAL) >= 0] > 0).all()
    with pytest.raises(ValueError, match="does not match"):
        resample_range_image(ring[:2], narrow, CANONICAL)


def test_a_field_of_view_that_misses_every_canonical_row_is_reported():
    assert shares_rows(PRESETS["VLP-16"], CANONICAL)
    assert not shares_rows(LidarSpec("sky", 16, 900, 60.0, -30.0, 100.0), CANONICAL)
