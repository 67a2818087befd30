"""M2DP and MapClosures baselines (optional packages, ``pip install -e '.[baselines]'``).

M2DP's tests need m2dp + scikit-learn (in the dev extra). The MapClosures package tests are skipped when
``map-closures`` is not installed (it is not in the dev extra: it pins numpy < 2.3, pydantic < 2.14 and
typer < 0.26); its local-map aggregation and ranking tests below run without it.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from model.baselines.map_closures import LocalMapBuilder, pose_yaw_deg, transform_points, window_transforms
from model.evaluation import EvalConfig, check_baselines
from model.evaluation.baselines import MapClosuresScorer
from model.range_image import LidarSpec, project, unproject
from tests.scenes import rotate_z, scene_points


def pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    a = np.radians(yaw_deg)
    out = np.eye(4)
    out[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    out[:2, 3] = [x, y]
    return out


# ---------------------------------------------------------------- M2DP

def test_m2dp_shape_sign_and_yaw_robustness():
    pytest.importorskip("sklearn")
    pytest.importorskip("m2dp")
    from model.baselines.m2dp import M2DPDescriptor

    spec = LidarSpec("m2dp", beams=16, width=360, fov_up_deg=15.0, fov_down_deg=15.0, max_range=80.0)
    m2dp = M2DPDescriptor(spec)  # 16 x 360 pixels: ~5,800 points, a fast test
    points = scene_points(spec)
    ref = m2dp.describe(project(points, spec).range)  # the evaluation's path: range image -> points
    assert ref.shape == (192,) and np.all(np.isfinite(ref)) and ref.sum() >= 0
    assert m2dp.distance(ref, ref) == 0.0
    other = m2dp.describe(project(scene_points(spec, seed=3), spec).range)
    far = m2dp.distance(other, ref)
    turned = {yaw: m2dp.distance(m2dp.describe(project(rotate_z(points, yaw), spec).range), ref)
              for yaw in (30.0, -30.0, 180.0)}
    # PCA alignment makes M2DP yaw invariant while the principal axes keep their signs ...
    assert turned[30.0] < 0.05 * far and turned[-30.0] < 0.05 * far
    # ... but the signs follow a fixed convention (sklearn's, like MATLAB's pca: largest loading > 0),
    # so some turns flip axes and give another descriptor: here a half turn is as far as another place.
    assert turned[180.0] > 0.5 * far
    moved = m2dp.describe(project(points + [0.5, -0.3, 0.0], spec).range)
    assert m2dp.distance(moved, ref) < 0.5 * far
    assert np.all(m2dp.describe_points(np.zeros((3, 3))) == 0)


def test_m2dp_missing_package_names_the_pip_command(monkeypatch):
    monkeypatch.setitem(sys.modules, "m2dp", None)  # import m2dp -> ImportError
    with pytest.raises(ImportError, match="pip install m2dp"):
        check_baselines(["m2dp"])


def test_unknown_baselines_are_refused():
    for bad in ("sift", "map_closures:0", "map_closures:x", "m2dp:3"):
        with pytest.raises(ValueError, match="unknown baseline"):
            check_baselines([bad])
    check_baselines(["scan_context", "fast_histogram"])


# ---------------------------------------------------------------- MapClosures: local maps, ranking

def test_window_transforms_use_past_frames_only_with_hand_checked_transforms():
    poses = np.stack([pose(0, 0, 0), pose(1, 0, 0), pose(2, 0, 0), pose(2, 0, 90), pose(9, 9, 0)])
    assert [j for j, _ in window_transforms(poses, 1, 5)] == [0, 1]
    frames = window_transforms(poses, 3, 3)
    assert [j for j, _ in frames] == [1, 2, 3]  # never frame 4
    transforms = dict(frames)
    np.testing.assert_allclose(transforms[3], np.eye(4), atol=1e-12)
    # Frame 3 sits at (2, 0) facing +y (its x axis = world +y, its y axis = world -x). Frame 1's origin,
    # world (1, 0), is offset (-1, 0) from it: x' = (-1, 0) . (0, 1) = 0, y' = (-1, 0) . (-1, 0) = 1.
    np.testing.assert_allclose(transform_points(np.zeros((1, 3)), transforms[1]), [[0.0, 1.0, 0.0]],
                               atol=1e-12)
    # Frame 1's point (1, 0, 0) is world (2, 0): frame 3's origin.
    np.testing.assert_allclose(transform_points(np.array([[1.0, 0, 0]]), transforms[1]), [[0, 0, 0]],
                               atol=1e-12)
    with pytest.raises(ValueError):
        window_transforms(poses, 2, 0)


def test_local_map_aggregates_the_window_into_the_query_frame():
    spec = LidarSpec("t", beams=4, width=8, fov_up_deg=5.0, fov_down_deg=5.0, max_range=80.0)
    ranges = np.full((4, 4, 8), -1.0, dtype=np.float32)
    for j in range(4):
        ranges[j, 1, 2] = 10.0 + j  # one point per frame, range 10 + j
    ranges[3] = 70.0  # the "future" frame 3: a full image of 70 m ranges
    poses = np.stack([pose(0, 0, 0), pose(1, 0, 0), pose(3, 0, 180), pose(50, 0, 0)])
    builder = LocalMapBuilder(ranges, poses, spec, window=2, voxel_size=None)
    local = builder.local_map(2)  # frames 1 and 2 only
    assert len(local) == 2
    expected = [transform_points(unproject(ranges[j], spec)[0], np.linalg.inv(poses[2]) @ poses[j])
                for j in (1, 2)]
    np.testing.assert_allclose(local, np.concatenate(expected), atol=1e-9)
    # By hand: frame 1's point lies at 11 m along its azimuth; frame 2 is 2 m ahead, turned by 180 deg.
    p1 = unproject(ranges[1], spec)[0][0]
    np.testing.assert_allclose(local[0], [2.0 - p1[0], -p1[1], p1[2]], atol=1e-9)
    assert np.all(np.linalg.norm(local, axis=1) < 20)  # nothing from frame 3 (70 m) or its pose


def test_map_closures_scores_rank_candidates_by_inliers_within_the_database():
    scorer = object.__new__(MapClosuresScorer)  # the ranking alone, without running the package
    scorer.tie_break = np.random.default_rng(0).uniform(0.0, 0.5, 20)
    scorer.candidates = [{} for _ in range(20)]
    scorer.candidates[15] = {2: (7, np.eye(4)), 5: (30, pose(0, 0, 10)), 12: (99, np.eye(4))}
    database = np.arange(0, 10)  # frame 12 is inside the exclusion window: never scored
    scores = scorer.scores(15, database)
    order = np.argsort(-scores, kind="stable")
    assert list(order[:2]) == [5, 2]
    assert np.all(scores[[j for j in range(10) if j not in (2, 5)]] < 0)
    assert np.all(scorer.scores(3, database) < 0)  # no candidates: only the fallback order
    yaw = scorer.yaw_many(np.array([[15, 5], [15, 3]]))
    assert yaw[0] == pytest.approx(10.0) and np.isnan(yaw[1])
    with pytest.raises(ValueError, match="rotate-queries"):
        MapClosuresScorer(None, EvalConfig(rotate_queries=True))


# ---------------------------------------------------------------- MapClosures: the package itself

def _world(seed: int, boxes: int = 80, size: float = 200.0) -> np.ndarray:
    """Walls of random rectangular buildings on flat ground (points on surfaces, no ray casting)."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(boxes):
        (cx, cy), (w, h) = rng.uniform(-size / 2, size / 2, 2), rng.uniform(2, 12, 2)
        a = rng.uniform(0, np.pi)
        t, side, z = rng.uniform(0, 1, 400), rng.integers(0, 4, 400), rng.uniform(0, 4, 400)
        u = np.where(side % 2 == 0, (t - 0.5) * w, np.where(side == 1, w / 2, -w / 2))
        v = np.where(side % 2 == 1, (t - 0.5) * h, np.where(side == 0, h / 2, -h / 2))
        parts.append(np.stack([cx + u * np.cos(a) - v * np.sin(a), cy + u * np.sin(a) + v * np.cos(a), z], 1))
    ground = rng.uniform(-size / 2, size / 2, (20000, 2))
    parts.append(np.c_[ground, np.zeros(len(ground))])
    return np.concatenate(parts)


def _view(world: np.ndarray, sensor: np.ndarray, radius: float = 50.0) -> np.ndarray:
    local = transform_points(world, np.linalg.inv(sensor))
    return local[np.hypot(local[:, 0], local[:, 1]) < radius]


def test_map_closures_finds_a_moved_turned_copy_with_its_yaw():
    pytest.importorskip("map_closures")
    from model.baselines.map_closures import MapClosuresDatabase

    world = _world(0)
    db = MapClosuresDatabase()
    assert db.add_and_match(0, _view(world, np.eye(4))) == {}
    for k in range(1, 5):  # other places; the package skips the 3 most recent ids anyway
        db.add_and_match(k, _view(_world(k), np.eye(4)))
    query_pose = pose(2.0, -1.0, 30.0)
    found = db.add_and_match(5, _view(world, query_pose))
    assert max(found, key=lambda j: found[j][0]) == 0
    inliers, transform = found[0]
    assert inliers >= 10
    # The package's transform maps the reference map into the query map: relative_yaw_deg's convention.
    true = np.linalg.inv(query_pose) @ np.eye(4)
    assert pose_yaw_deg(transform) == pytest.approx(pose_yaw_deg(true), abs=3.0)
    np.testing.assert_allclose(transform[:2, 3], true[:2, 3], atol=1.0)
    with pytest.raises(ValueError, match="increasing"):
        db.add_and_match(5, _view(world, query_pose))
