"""Over() of Eq. (10) and the batched overlap tables."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.overlap import (
    OverlapComputer,
    cached_overlap_table,
    max_overlap_distance,
    overlap,
    overlap_of_images,
    window_pairs,
)
from model.range_image import LidarSpec, project

SPEC = LidarSpec("test", beams=16, width=120, fov_up_deg=10.0, fov_down_deg=20.0, max_range=50.0)


def pose(x: float = 0.0, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    mat = np.eye(4)
    mat[:2, :2] = [[c, -s], [s, c]]
    mat[:2, 3] = [x, y]
    return mat


def box_room(rng: np.random.Generator, n: int = 40000) -> np.ndarray:
    """World points on the walls of a 40 x 30 m room plus a floor at z = -1.7 and some pillars."""
    pts = []
    for _ in range(n // 4):
        t = rng.uniform(-1, 1)
        z = rng.uniform(-1.7, 3.0)
        pts += [(20 * t, 15, z), (20 * t, -15, z), (20, 15 * t, z), (-20, 15 * t, z)]
    floor = np.c_[rng.uniform(-20, 20, n // 2), rng.uniform(-15, 15, n // 2), np.full(n // 2, -1.7)]
    pillar = np.c_[rng.uniform(4, 5, n // 8), rng.uniform(2, 3, n // 8), rng.uniform(-1.7, 3, n // 8)]
    return np.concatenate([np.array(pts), floor, pillar])


def scan(world: np.ndarray, sensor_pose: np.ndarray) -> np.ndarray:
    local = (world - sensor_pose[:3, 3]) @ sensor_pose[:3, :3]
    return project(local, SPEC).range


@pytest.fixture(scope="module")
def world() -> np.ndarray:
    return box_room(np.random.default_rng(0))


def test_identical_scans_give_one(world: np.ndarray) -> None:
    img = scan(world, pose(1.0, 2.0, 30.0))
    assert overlap(img, img, pose(1.0, 2.0, 30.0), pose(1.0, 2.0, 30.0), SPEC) == 1.0


def test_far_apart_gives_zero(world: np.ndarray) -> None:
    img = scan(world, pose())
    far = pose(max_overlap_distance(SPEC) + 5.0, 0.0)
    assert overlap(img, img, pose(), far, SPEC) == 0.0


def test_pose_convention_rotation_by_whole_columns(world: np.ndarray) -> None:
    # The same place seen with the sensor turned by 3 columns: Over() must undo the rotation from the poses.
    k = 3
    p_r, p_q = pose(0.5, -1.0, 0.0), pose(0.5, -1.0, k * SPEC.column_deg)
    img_r, img_q = scan(world, p_r), scan(world, p_q)
    # Turning the sensor by +k columns turns the cloud by -k in its frame: the image rolls by +k.
    assert np.mean(img_q == np.roll(img_r, k, axis=1)) > 0.99
    assert overlap(img_q, img_r, p_q, p_r, SPEC) > 0.99
    # With the wrong (inverse) relative rotation the images no longer line up.
    assert overlap(img_q, img_r, p_r, p_q, SPEC) < 0.8


def test_known_value_half_pixels_moved_beyond_delta() -> None:
    rng = np.random.default_rng(1)
    img = rng.uniform(5, 40, SPEC.shape).astype(np.float32)
    other = img.copy()
    other[:, : SPEC.width // 2] += 2.0  # beyond delta = 1 m
    other[:, SPEC.width // 2:] += 0.9  # within delta
    assert overlap(other, img, pose(), pose(), SPEC) == pytest.approx(0.5, abs=1e-9)
    assert overlap(other, img, pose(), pose(), SPEC, delta=2.5) == 1.0


def test_denominator_is_the_smaller_valid_count() -> None:
    rng = np.random.default_rng(2)
    img = rng.uniform(5, 40, SPEC.shape).astype(np.float32)
    query = img.copy()
    query[:, ::2] = -1.0  # half the pixels invalid, the rest identical
    assert overlap_of_images(query, img) == 1.0
    quarter = query.copy()
    top = quarter[: SPEC.beams // 2]
    top[top > 0] += 5.0  # half of the remaining valid pixels disagree
    assert overlap_of_images(quarter, img) == pytest.approx(0.5)


def test_empty_images_give_zero_not_nan() -> None:
    empty = np.full(SPEC.shape, -1.0, dtype=np.float32)
    assert overlap(empty, empty, pose(), pose(), SPEC) == 0.0


def test_translation_lowers_overlap_monotonically(world: np.ndarray) -> None:
    p0 = pose()
    img0 = scan(world, p0)
    values = [overlap(scan(world, pose(d, 0.0)), img0, pose(d, 0.0), p0, SPEC) for d in (0.0, 2.0, 8.0)]
    assert values[0] == 1.0
    assert values[0] > values[1] > values[2] > 0.0


def test_batched_matches_scalar(world: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    poses = np.stack([pose(rng.uniform(-8, 8), rng.uniform(-6, 6), rng.uniform(-180, 180)) for _ in range(6)])
    ranges = np.stack([scan(world, p) for p in poses])
    pairs = np.array([(q, r) for q in range(6) for r in range(6)])
    batched = OverlapComputer(SPEC).pairs(ranges, poses, pairs)
    scalar = np.array([overlap(ranges[q], ranges[r], poses[q], poses[r], SPEC) for q, r in pairs])
    # float32 vs float64 may move a point across a pixel border now and then.
    np.testing.assert_allclose(batched, scalar, atol=2e-3)
    assert np.all(batched[pairs[:, 0] == pairs[:, 1]] == 1.0)


def test_batched_small_chunks_agree(world: np.ndarray) -> None:
    poses = np.stack([pose(0, 0), pose(3, 1, 20), pose(-4, 2, 90)])
    ranges = np.stack([scan(world, p) for p in poses])
    pairs = np.array([(1, 0), (2, 0), (0, 1), (2, 1)])
    full = OverlapComputer(SPEC).pairs(ranges, poses, pairs)
    tiny = OverlapComputer(SPEC, chunk_points=10).pairs(ranges, poses, pairs)
    np.testing.assert_array_equal(full, tiny)


def test_under_transforms_is_over_with_the_pose_given_and_the_roles_swapped(world: np.ndarray) -> None:
    rng = np.random.default_rng(4)
    poses = np.stack([pose(rng.uniform(-8, 8), rng.uniform(-6, 6), rng.uniform(-180, 180)) for _ in range(5)])
    ranges = np.stack([scan(world, p) for p in poses])
    query = 0
    # query frame -> each reference's frame
    transforms = np.stack([np.linalg.solve(poses[r], poses[query]) for r in range(5)])
    got = OverlapComputer(SPEC, chunk_points=30_000).under_transforms(ranges[query], ranges, transforms)
    scalar = np.array([overlap(ranges[r], ranges[query], poses[r], poses[query], SPEC) for r in range(5)])
    np.testing.assert_allclose(got, scalar, atol=2e-3)
    assert got[query] == 1.0
    # a wrong pose (the query moved 6 m) scores lower than the right one for every reference
    wrong = transforms.copy()
    wrong[:, 0, 3] += 6.0
    assert np.all(OverlapComputer(SPEC).under_transforms(ranges[query], ranges, wrong) < got)
    with pytest.raises(ValueError, match="transforms"):
        OverlapComputer(SPEC).under_transforms(ranges[query], ranges, transforms[:2])
    with pytest.raises(ValueError, match="spec"):
        OverlapComputer(SPEC).under_transforms(ranges[query][:, :10], ranges, transforms)
    empty = np.full(SPEC.shape, -1.0, dtype=np.float32)
    assert np.all(OverlapComputer(SPEC).under_transforms(empty, ranges, transforms) == 0.0)


def test_batched_rejects_bad_input() -> None:
    ranges = np.full((2, *SPEC.shape), -1.0, dtype=np.float32)
    with pytest.raises(ValueError, match="out of range"):
        OverlapComputer(SPEC).pairs(ranges, np.stack([np.eye(4)] * 2), np.array([[0, 2]]))
    with pytest.raises(ValueError, match="poses"):
        OverlapComputer(SPEC).pairs(ranges, np.stack([np.eye(4)] * 3), np.array([[0, 1]]))


def test_window_pairs_respects_exclusion_and_distance() -> None:
    poses = np.stack([pose(float(i), 0.0) for i in range(10)])
    pairs = window_pairs(poses, SPEC, exclusion=3, max_distance=5.5)
    assert len(pairs) > 0
    assert np.all(pairs[:, 1] < pairs[:, 0] - 3)
    assert np.all(pairs[:, 0] - pairs[:, 1] <= 5)
    expected = {(q, r) for q in range(10) for r in range(10) if 3 < q - r <= 5}
    assert {tuple(p) for p in pairs.tolist()} == expected


def test_cached_table_round_trip(tmp_path, world: np.ndarray) -> None:
    poses = np.stack([pose(0, 0), pose(2, 0), pose(4, 0)])
    ranges = np.stack([scan(world, p) for p in poses]).astype(np.float16)
    pairs = np.array([(1, 0), (2, 0), (2, 1)])
    first = cached_overlap_table(ranges, poses, pairs, SPEC, tmp_path, progress=False)
    assert len(list(tmp_path.glob("overlap_*.npz"))) == 1
    second = cached_overlap_table(ranges, poses, pairs, SPEC, tmp_path, progress=False)
    np.testing.assert_array_equal(first.values, second.values)
    dense = first.dense(symmetric=True)
    assert dense[1, 0] == dense[0, 1] == first.values[0]
    assert np.all(np.diag(dense) == 1.0)
