import math

import numpy as np
import pytest
import torch

from model.baselines.base import NetworkDescriptor, PlaceDescriptor, YawDescriptor
from model.baselines.fast_histogram import FastHistogram
from model.baselines.scan_context import ScanContext
from model.cctnet import CCTNetConfig, build_model
from model.checkpoint import load_model, save_checkpoint
from model.range_image import PRESETS, LidarSpec, project
from tests.scenes import rotate_z, scene_points

SPEC = PRESETS["VLP-16"]


def test_scan_context_cells_by_hand():
    sc = ScanContext(SPEC)
    points = np.array(
        [
            [10.0, 0.0, 0.5],  # radius 10 -> ring floor(10/80*20) = 2; azimuth 0 -> sector floor(30) = 30
            [-5.0, -0.01, 1.0],  # ring 1; azimuth just above -pi -> sector 0
            [-5.0, -0.01, 3.0],  # same cell, higher: the maximum wins
            [90.0, 0.0, 1.0],  # beyond 80 m: dropped
        ]
    )
    grid = sc.describe_points(points)
    assert grid.shape == (20, 60)
    assert grid[2, 30] == pytest.approx(2.5)  # z + 2 m sensor height
    assert grid[1, 0] == pytest.approx(5.0)
    assert np.count_nonzero(grid) == 2
    np.testing.assert_allclose(sc.ring_key(grid)[[1, 2]], [5.0 / 60, 2.5 / 60])


def _sector_centred_cloud(n: int = 400, seed: int = 0) -> np.ndarray:
    """Points whose azimuths stay 1 degree or more away from sector borders (6 degree sectors)."""
    rng = np.random.default_rng(seed)
    sector = rng.integers(0, 60, n)
    azimuth = -math.pi + np.radians(sector * 6.0 + 3.0 + rng.uniform(-2.0, 2.0, n))
    radius = rng.uniform(1.0, 79.0, n)
    return np.stack([radius * np.cos(azimuth), radius * np.sin(azimuth), rng.uniform(-1.5, 4.0, n)], 1)


@pytest.mark.parametrize("k", [0, 1, 15, 30, 47])
def test_scan_context_yaw_and_zero_distance_for_sector_rotations(k):
    sc = ScanContext(SPEC)
    cloud = _sector_centred_cloud()
    ref, query = sc.describe_points(cloud), sc.describe_points(rotate_z(cloud, 6.0 * k))
    np.testing.assert_array_equal(query, np.roll(ref, k, axis=1))
    expected = (6.0 * k + 180.0) % 360.0 - 180.0 if k != 30 else 180.0
    assert sc.relative_yaw(query, ref) == pytest.approx(expected)
    assert sc.distance(query, ref) == pytest.approx(0.0, abs=1e-12)
    assert sc.distance(query, sc.describe_points(_sector_centred_cloud(seed=1))) > 0.1


def test_scan_context_from_range_images():
    sc = ScanContext(SPEC)
    points = scene_points(SPEC)
    ref = sc.describe(project(points, SPEC).range)
    query = sc.describe(project(rotate_z(points, 90.0), SPEC).range)
    other = sc.describe(project(scene_points(SPEC, seed=3), SPEC).range)
    assert abs(sc.relative_yaw(query, ref) - 90.0) <= 6.0
    assert sc.distance(query, ref) < sc.distance(other, ref)


def test_batch_ring_keys_equal_the_point_cloud_path_and_ignore_yaw():
    sc = ScanContext(SPEC)
    images = np.stack([project(scene_points(SPEC, seed=s), SPEC).range for s in range(3)]
                      + [project(rotate_z(scene_points(SPEC), 90.0), SPEC).range])
    expected = np.stack([sc.ring_key(sc.describe(img)) for img in images])
    got = sc.ring_keys(images)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
    assert got.shape == (4, sc.rings) and got[0].sum() > 0
    # a whole-sector yaw only permutes a ring's cells, so its mean is unchanged
    sectors_cols = SPEC.width // sc.sectors
    rolled = sc.ring_keys(np.roll(images[:1], 5 * sectors_cols, axis=2))
    np.testing.assert_allclose(rolled, got[:1], atol=1e-9)
    with pytest.raises(ValueError, match="expected range images"):
        sc.ring_keys(images[0])


def test_fast_histogram_known_distance_and_invariance():
    spec = LidarSpec("t", beams=4, width=10, fov_up_deg=5.0, fov_down_deg=5.0, max_range=80.0)
    fh = FastHistogram(spec)  # 80 bins of 1 m
    near = fh.describe(np.full((4, 10), 0.5))
    far = fh.describe(np.full((4, 10), 1.5))
    assert near.sum() == pytest.approx(1.0) and near[0] == 1.0 and far[1] == 1.0
    assert fh.distance(near, far) == pytest.approx(1.0)  # all mass moves by one 1 m bin
    assert fh.distance(near, near) == 0.0
    empty = fh.describe(np.full((4, 10), -1.0))
    assert np.all(empty == 0) and np.isfinite(fh.distance(empty, near))
    fh = FastHistogram(SPEC)
    points = scene_points(SPEC)
    a = fh.describe(project(points, SPEC).range)
    b = fh.describe(project(rotate_z(points, 133.0), SPEC).range)
    assert fh.distance(a, b) < 0.05


def test_network_descriptor_behind_the_interface(tmp_path):
    spec = LidarSpec("t16", beams=16, width=40, fov_up_deg=15.0, fov_down_deg=15.0, max_range=80.0)
    config = CCTNetConfig(height=16, width=40, ccm_channels=(4,) * 9, d_model=8, heads=2, ffn_dim=16,
                          netvlad_clusters=4, descriptor_dim=8)
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "m.pt", build_model(config), spec, {"name": "tiny"})
    net = NetworkDescriptor(load_model(tmp_path / "m.pt"))
    image = np.random.default_rng(0).uniform(1, 50, (16, 40)).astype(np.float32)
    d = net.describe(image)
    assert d.shape == (8,)
    assert net.distance(d, d) == pytest.approx(0.0, abs=1e-6)
    assert net.distance(d, -d) == pytest.approx(1.0, abs=1e-6)
    assert net.distance(net.describe(np.roll(image, 13, axis=1)), d) == pytest.approx(0.0, abs=1e-6)
    assert isinstance(net, PlaceDescriptor) and not isinstance(net, YawDescriptor)
    assert isinstance(ScanContext(SPEC), YawDescriptor)
    histogram = FastHistogram(SPEC)
    assert isinstance(histogram, PlaceDescriptor) and not isinstance(histogram, YawDescriptor)
