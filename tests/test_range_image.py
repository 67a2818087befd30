import math

import numpy as np
import pytest

from model.range_image import INVALID_RANGE, PRESETS, LidarSpec, get_preset, project, unproject

SPEC = PRESETS["HDL-64E"]


def _point(azimuth_deg: float, elevation_deg: float, r: float) -> np.ndarray:
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([r * math.cos(e) * math.cos(a), r * math.cos(e) * math.sin(a), r * math.sin(e)])


def _rotate_z(points: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return points @ rot.T


@pytest.mark.parametrize(
    ("azimuth", "elevation", "row", "col"),
    [
        # u = floor(900/2 * (1 - az/180)); v = floor(64 * (1 - (el + 25)/28))
        (0.1, 2.9, 0, 449),
        (-0.1, 2.9, 0, 450),
        (90.2, -10.0, 29, 224),
        (-179.9, -24.9, 63, 899),
        (179.9, -24.9, 63, 0),
    ],
)
def test_point_lands_on_expected_pixel(azimuth, elevation, row, col):
    img = project(_point(azimuth, elevation, 10.0)[None], SPEC)
    assert img.range[row, col] == pytest.approx(10.0)
    assert img.index[row, col] == 0
    assert (img.range > 0).sum() == 1


def test_closest_point_wins_and_index_points_back():
    pts = np.stack([_point(30.05, -5.0, r) for r in (20.0, 7.0, 12.0)])
    img = project(pts, SPEC)
    (v,), (u,) = np.nonzero(img.valid)
    assert img.range[v, u] == pytest.approx(7.0)
    assert img.index[v, u] == 1


def _lexsort_winners(pixel: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """The projection's rule written as a sort: by pixel, then range, then point; each pixel's first."""
    order = np.lexsort((np.arange(len(pixel)), ranges, pixel))
    first = np.r_[True, pixel[order][1:] != pixel[order][:-1]]
    return np.sort(order[first])


@pytest.mark.parametrize("pixels", [64 * 900, 128 * 2048])  # 16-bit pixel numbers and wider ones
def test_closest_per_pixel_is_the_lexicographic_rule_ties_included(pixels):
    from model.range_image import closest_per_pixel

    rng = np.random.default_rng(pixels)
    pixel = rng.integers(0, pixels, 20_000)
    pixel[:5000] = rng.integers(0, 50, 5000)  # crowded pixels
    ranges = np.round(rng.uniform(1.0, 9.0, len(pixel)), 1)  # many equal ranges within a pixel
    got = closest_per_pixel(pixel, ranges, pixels)
    assert np.array_equal(np.sort(got), _lexsort_winners(pixel, ranges))
    assert len(closest_per_pixel(pixel[:0], ranges[:0], pixels)) == 0


def test_projection_of_a_dense_scan_keeps_the_closest_first_point_per_pixel():
    rng = np.random.default_rng(3)
    pts = rng.uniform(-60, 60, (50_000, 3)) * [1, 1, 0.05]
    pts = np.concatenate([pts, pts[:2000], pts[:500] * 1.5])  # exact duplicates: the first must win
    img = project(pts, SPEC)
    r = np.linalg.norm(pts, axis=1)
    from model.range_image import pixel_coordinates

    v, u, ranges = pixel_coordinates(pts, SPEC)
    assert np.array_equal(ranges, r)  # the range is np.linalg.norm's, bit for bit
    keep = np.nonzero((r >= SPEC.min_range) & (r <= SPEC.max_range) & (v >= 0) & (v < SPEC.beams))[0]
    winners = keep[_lexsort_winners(v[keep] * SPEC.width + u[keep], r[keep])]
    want = np.full(SPEC.shape, -1, dtype=np.int64)
    want[v[winners], u[winners]] = winners
    assert np.array_equal(img.index, want)
    assert np.array_equal(img.range[img.valid], r[img.index[img.valid]].astype(np.float32))


def test_invalid_points_are_dropped_and_empty_pixels_marked():
    pts = np.array([[np.nan, 0, 0], [np.inf, 1, 1], [1000.0, 0, 0], [0, 0, 0], [0.1, 0, 0]])
    img = project(pts, SPEC)
    assert not img.valid.any()
    assert (img.range == INVALID_RANGE).all()
    assert (img.index == -1).all()
    assert not img.valid.any() and project(np.zeros((0, 4)), SPEC).range.shape == SPEC.shape


@pytest.mark.parametrize("preset", list(PRESETS))
@pytest.mark.parametrize("k", [1, 7, 450, 899])
def test_rotation_by_k_columns_rolls_by_k(preset, k):
    spec = PRESETS[preset]
    rng = np.random.default_rng(k)
    az = rng.uniform(-180, 180, 20000)
    # keep points away from column borders so that floating-point rounding cannot move them
    col_w = 360.0 / spec.width
    az = (np.floor(az / col_w) + rng.uniform(0.05, 0.95, az.shape)) * col_w
    el = rng.uniform(-spec.fov_down_deg + 0.5, spec.fov_up_deg - 0.5, az.shape)
    pts = np.stack([_point(a, e, r) for a, e, r in zip(az, el, rng.uniform(2, 60, az.shape), strict=True)])
    base = project(pts, spec).range
    rotated = project(_rotate_z(pts, math.radians(k * col_w)), spec).range
    np.testing.assert_array_equal(rotated, np.roll(base, -k, axis=1))


def test_unproject_reprojects_to_same_pixels():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-30, 30, (5000, 3))
    img = project(pts, SPEC)
    xyz, pix = unproject(img.range, SPEC)
    again = project(xyz, SPEC)
    np.testing.assert_allclose(again.range.reshape(-1)[pix], img.range.reshape(-1)[pix], rtol=1e-5)


def test_presets_and_validation():
    assert get_preset("hdl-64e").shape == (64, 900)
    assert PRESETS["HDL-32E"].shape == (32, 900) and PRESETS["VLP-16"].shape == (16, 900)
    with pytest.raises(KeyError, match="known"):
        get_preset("nope")
    with pytest.raises(ValueError):
        LidarSpec("bad", beams=0, width=10, fov_up_deg=1, fov_down_deg=1, max_range=10)
    assert LidarSpec.from_dict(SPEC.to_dict()) == SPEC
