from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from model.cctnet import CCTNetConfig, build_model, prepare_input
from model.formats import read_kitti_bin
from model.range_image import PRESETS, project
from model.yaw import circular_correlation, estimate_yaw, estimate_yaw_batch
from tests.scenes import rotate_z, scene_points

SPEC = PRESETS["VLP-16"]  # 16 x 900: 0.4 deg per column
REAL_SCAN = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti-real" / "000015.bin"
ANGLES = (0.0, 17.3, 90.0, 180.0, 271.8)
TINY = CCTNetConfig(
    height=16, width=900, ccm_channels=(4, 4, 8, 8, 8, 8, 8, 8, 8), d_model=16, heads=2, ffn_dim=32,
    netvlad_clusters=8, descriptor_dim=16,
)


def _expected(angle: float) -> float:
    return (angle + 180.0) % 360.0 - 180.0 if angle != 180.0 else 180.0


def _angle_error(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


@pytest.fixture(scope="module")
def scene():
    torch.manual_seed(0)
    net = build_model(TINY).train()
    points = scene_points(SPEC)
    with torch.no_grad():  # BatchNorm statistics from the scene itself, then eval mode
        net(prepare_input(project(points, SPEC).range[None]))
    net.eval()

    def features(pts: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net.forward_features(prepare_input(project(pts, SPEC).range[None]))[0].numpy()

    return points, features


@pytest.mark.parametrize("angle", ANGLES)
def test_yaw_of_rotated_synthetic_cloud_from_network_features(scene, angle):
    points, features = scene
    yaw, score = estimate_yaw(features(rotate_z(points, angle)), features(points))
    assert -180.0 < yaw <= 180.0
    assert _angle_error(angle, yaw) < 1.0
    assert score > 0.9


def test_yaw_batch_against_many_references(scene):
    points, features = scene
    ref = features(points)
    refs = np.stack([features(rotate_z(points, -a)) for a in ANGLES])  # references rotated the other way
    yaws, scores = estimate_yaw_batch(ref, refs)
    for a, yaw, score in zip(ANGLES, yaws, scores, strict=True):
        assert _angle_error(a, yaw) < 1.0 and score > 0.9


@pytest.mark.parametrize("shift", [0, 1, 17, 225, 450, 899])
def test_integer_shifts_are_exact_and_sign_follows_the_projection(shift):
    # rotating by +theta rolls the image by -theta/0.4 columns (model/range_image.py)
    ref = np.random.default_rng(shift).normal(size=(8, 900))
    yaw, score = estimate_yaw(np.roll(ref, -shift, axis=1), ref)
    assert yaw == pytest.approx(_expected(shift * 0.4), abs=1e-9)
    assert score == pytest.approx(1.0)


@pytest.mark.parametrize("fraction", [-0.4, -0.25, 0.1, 0.3])
def test_sub_column_interpolation(fraction):
    width = 360
    u = np.arange(width)

    def bump(centre: float) -> np.ndarray:  # a smooth circular feature, sampled at integer columns
        d = (u - centre + width / 2) % width - width / 2
        return np.exp(-0.5 * (d / 4.0) ** 2)[None]

    shift = 40 + fraction
    yaw, _ = estimate_yaw(bump(100.0 - shift), bump(100.0))
    assert yaw == pytest.approx(shift, abs=0.05)  # 1 deg per column here; integer peak alone is 0.3 off


def test_constant_features_give_zero_score_and_no_nan():
    yaw, score = estimate_yaw(np.ones((4, 30)), np.ones((4, 30)))
    assert np.isfinite(yaw) and score == 0.0
    corr = circular_correlation(np.zeros((4, 30)), np.random.default_rng(0).normal(size=(4, 30)))
    assert np.all(corr == 0.0)


def test_shape_errors():
    with pytest.raises(ValueError):
        estimate_yaw(np.zeros((4, 30)), np.zeros((4, 31)))
    with pytest.raises(ValueError):
        estimate_yaw(np.zeros((4, 30)), np.zeros((2, 4, 30)))


@pytest.mark.skipif(not REAL_SCAN.is_file(), reason=f"real KITTI scan not found at {REAL_SCAN}")
def test_yaw_and_invariance_on_a_real_kitti_scan():
    spec = PRESETS["HDL-64E"]
    points = read_kitti_bin(REAL_SCAN)[:, :3]
    torch.manual_seed(0)
    net = build_model(replace(TINY, height=64)).train()
    image = prepare_input(project(points, spec).range[None])
    with torch.no_grad():
        net(image)  # BatchNorm statistics from the scan, then eval mode
        net.eval()
        ref_feat = net.forward_features(image)
        ref_desc = net.forward_head(ref_feat)
        elsewhere = net(prepare_input(project(scene_points(spec), spec).range[None]))
        other_distance = 1.0 - float((elsewhere * ref_desc).sum())
        for angle in (17.3, 271.8):
            query = prepare_input(project(rotate_z(points, angle), spec).range[None])
            feat = net.forward_features(query)
            yaw, _ = estimate_yaw(feat[0].numpy(), ref_feat[0].numpy())
            assert _angle_error(angle, yaw) < 1.0
            # not a whole-column rotation, so the image is resampled: nearly, not exactly, invariant.
            # An untrained net maps every scan close together, so compare with another place's distance.
            rotated_distance = 1.0 - float((net.forward_head(feat) * ref_desc).sum())
            assert rotated_distance < 0.05 * other_distance
