"""Training augmentations (model.augment): shape- and NaN-safe, off = untouched, sensors land rows right."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.augment import RANDOM_SENSORS, AugmentConfig, Augmenter, SensorView, shifted
from model.canonical import canonical_range_image
from model.range_image import INVALID_RANGE, datasheet_elevations_deg, get_preset, range_image, unproject

CANONICAL = get_preset("HDL-64E")


def street_image(spec=CANONICAL) -> np.ndarray:
    """Ground 1.73 m below the sensor and a cylindrical wall 15 m away, with an empty sky."""
    el = np.radians(spec.beam_elevations_deg())[:, None] * np.ones((1, spec.width))
    ground = np.where(el < 0, 1.73 / np.sin(np.maximum(-el, 1e-9)), np.inf)
    wall = 15.0 / np.cos(el)
    wall = np.where(wall * np.sin(el) < 4.0, wall, np.inf)  # 4 m above the sensor, then sky
    img = np.minimum(ground, wall)
    return np.where(np.isfinite(img) & (img <= spec.max_range), img, INVALID_RANGE).astype(np.float32)


def well_formed(out: np.ndarray, shape: tuple[int, int]) -> None:
    assert out.shape == shape and out.dtype == np.float32
    assert np.isfinite(out).all()
    assert ((out > 0) | (out == INVALID_RANGE)).all()


ONE_EACH = {"row_dropout": {"row_dropout": 0.3}, "translate": {"translate_m": 2.0},
            "occlusion": {"occlusion_share": 1.0}, "noise": {"range_noise_m": 0.05},
            "sensor": {"sensor_share": 1.0}, "all": {"row_dropout": 0.1, "translate_m": 1.0,
                                                     "occlusion_share": 0.5, "range_noise_m": 0.02,
                                                     "sensor_share": 0.5}}


@pytest.mark.parametrize("kind", list(ONE_EACH))
def test_each_augmentation_keeps_shape_and_conventions(kind: str) -> None:
    img = street_image()
    batch = np.stack([img, img, np.full_like(img, INVALID_RANGE)])  # an empty scan too
    before = batch.copy()
    aug = Augmenter(AugmentConfig(**ONE_EACH[kind]), CANONICAL)
    out = aug(batch, np.random.default_rng(3))
    np.testing.assert_array_equal(batch, before)  # the input is not modified
    assert out.shape == batch.shape
    for o in out:
        well_formed(o, CANONICAL.shape)
    if kind not in ("occlusion", "all"):  # an occluding vehicle may appear in an empty scan; nothing else
        assert not (out[2] > 0).any()
    if kind != "noise":
        assert not np.array_equal(out[0], img) or not np.array_equal(out[1], img)  # it did something


def test_off_draws_nothing_and_returns_the_images() -> None:
    batch = np.stack([street_image()] * 2)
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    assert not AugmentConfig().active
    assert Augmenter(AugmentConfig(sensors=("VLP-16",)), CANONICAL)(batch, rng) is batch
    assert rng.bit_generator.state == state


def test_row_dropout_blanks_whole_rows() -> None:
    img = street_image()
    out = Augmenter(AugmentConfig(row_dropout=0.5), CANONICAL).one(img, np.random.default_rng(1))
    dropped = (out == INVALID_RANGE).all(axis=1) & (img > 0).any(axis=1)
    assert 10 < dropped.sum() < 54
    np.testing.assert_array_equal(out[~dropped], img[~dropped])


def test_shift_by_zero_is_exact_and_a_shift_moves_the_wall() -> None:
    img = street_image()
    np.testing.assert_array_equal(shifted(img, CANONICAL, 0.0, 0.0), img)
    ahead = CANONICAL.width // 2  # the column of azimuth 0 (straight ahead, +x)
    horizon = int(np.argmin(np.abs(CANONICAL.beam_elevations_deg())))
    moved = shifted(img, CANONICAL, 2.0, 0.0)
    xyz, _ = unproject(img, CANONICAL)
    np.testing.assert_array_equal(moved, range_image(xyz - [2.0, 0.0, 0.0], CANONICAL))  # the projector's
    # The wall straight ahead is 2 m nearer, behind 2 m farther (to within the pixels' angular size).
    assert moved[horizon, ahead] == pytest.approx(13.0, abs=0.15)
    assert moved[horizon, 0] == pytest.approx(17.0, abs=0.15)


def test_occlusion_is_one_wedge_of_blanks_or_nearer_ranges() -> None:
    img = street_image()
    aug = Augmenter(AugmentConfig(occlusion_share=1.0, occlusion_max_deg=40.0), CANONICAL)
    kinds = set()
    for seed in range(12):
        out = aug.one(img, np.random.default_rng(seed))
        changed = (out != img).any(axis=0)
        assert changed.sum() * CANONICAL.column_deg <= 40.0 + CANONICAL.column_deg
        cols = np.nonzero(changed)[0]
        if not len(cols):
            continue
        gaps = np.diff(np.concatenate([cols, [cols[0] + CANONICAL.width]]))
        assert (gaps > 1).sum() <= 1  # one contiguous wedge (it may wrap around the image's edge)
        region, orig = out[:, cols], img[:, cols]
        if (region == INVALID_RANGE).all():
            kinds.add("blind")
        else:
            hit = region != orig
            assert (region[hit] < 8.0 / math.cos(math.radians(21))).all()
            assert ((orig[hit] <= 0) | (region[hit] < orig[hit])).all()
            kinds.add("occluder")
    assert kinds == {"blind", "occluder"}


def test_range_noise_keeps_empty_pixels_empty() -> None:
    img = street_image()
    out = Augmenter(AugmentConfig(range_noise_m=0.1), CANONICAL).one(img, np.random.default_rng(2))
    np.testing.assert_array_equal(out <= 0, img <= 0)
    diff = (out - img)[img > 0]
    assert 0.08 < diff.std() < 0.12


def beam_points(name: str, r: float = 10.0) -> np.ndarray:
    """One point per beam of the published table and column of the sensor's image, ``r`` metres away."""
    spec = get_preset(name)
    el = np.radians(datasheet_elevations_deg(name))[:, None]
    az = spec.column_azimuths_rad()[None, :]
    el, az = np.broadcast_arrays(el, az)
    xyz = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1)
    return xyz.reshape(-1, 3)


@pytest.mark.parametrize("name", RANDOM_SENSORS)
def test_sensor_view_fills_the_pixels_a_real_scan_of_that_sensor_fills(name: str) -> None:
    """A scan of the sensor (a point per beam and column) through the service's path (model.canonical)
    fills exactly the canonical pixels that the augmentation fills from a full canonical image."""
    real = canonical_range_image(beam_points(name), get_preset(name), CANONICAL)
    full = np.full(CANONICAL.shape, 10.0, dtype=np.float32)
    out = SensorView.build(name, CANONICAL).apply(full, CANONICAL)
    np.testing.assert_array_equal(out > 0, real > 0)
    assert (out[out > 0] == 10.0).all()


def row_coded() -> np.ndarray:
    """Every pixel holds 1 + its row, so an output pixel tells which canonical row it was read from."""
    return np.repeat(np.arange(1.0, CANONICAL.beams + 1, dtype=np.float32)[:, None], CANONICAL.width, 1)


def test_hdl64e_table_keeps_rows_in_place_and_empties_the_ones_its_beams_skip() -> None:
    out = SensorView.build("HDL-64E", CANONICAL).apply(row_coded(), CANONICAL)
    filled = (out > 0).all(axis=1)
    assert ((out > 0).any(axis=1) == filled).all()  # rows are all full or all empty
    rows = np.nonzero(filled)[0]
    np.testing.assert_array_equal(out[rows], row_coded()[rows])  # every beam on its own row
    assert 0 < (~filled).sum() < 20  # the uneven beams leave some rows empty


def test_vlp16_fills_rows_from_the_nearest_beam_within_its_field_of_view() -> None:
    out = SensorView.build("VLP-16", CANONICAL).apply(row_coded(), CANONICAL)
    el = CANONICAL.beam_elevations_deg()
    beam_step = 2.0
    for r in range(CANONICAL.beams):
        values = np.unique(out[r])
        if el[r] < -15.0 - beam_step / 2:
            assert (values == INVALID_RANGE).all(), r
            continue
        assert len(values) == 1 and values[0] > 0, r
        source = int(values[0]) - 1
        assert abs(el[source] - el[r]) <= beam_step / 2 + CANONICAL.fov_deg / CANONICAL.beams, r
    assert len(np.unique(out[out > 0])) <= 16  # at most one source row per beam


def test_config_refuses_bad_values() -> None:
    with pytest.raises(KeyError):
        AugmentConfig(sensor_share=0.5, sensors=("HDL-128",))
    with pytest.raises(ValueError):
        AugmentConfig(row_dropout=1.5)
    with pytest.raises(ValueError):
        AugmentConfig(occlusion_max_deg=200.0)
    with pytest.raises(ValueError):
        AugmentConfig(sensor_share=0.5, sensors=())
