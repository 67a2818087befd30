"""The near/far pair AUC of scripts.real_pair_auc and the KITTI poses writer of scripts.real_odometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model.datasets import read_kitti_poses
from scripts.real_odometry import write_kitti_poses
from scripts.real_pair_auc import auc, pair_masks


def brute_auc(pos: np.ndarray, neg: np.ndarray) -> float:
    return float(np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg]))


def test_auc_counts_ordered_pairs_and_ties_half() -> None:
    assert auc(np.array([3.0, 4.0]), np.array([1.0, 2.0])) == 1.0
    assert auc(np.array([1.0]), np.array([2.0])) == 0.0
    assert auc(np.array([1.0, 1.0]), np.array([1.0])) == 0.5
    rng = np.random.default_rng(0)
    pos, neg = rng.integers(0, 6, 40).astype(float), rng.integers(0, 6, 30).astype(float)
    assert auc(pos, neg) == pytest.approx(brute_auc(pos, neg))


def test_pair_masks_split_by_distance() -> None:
    poses = np.repeat(np.eye(4)[None], 4, 0)
    poses[:, 0, 3] = [0.0, 2.0, 25.0, 50.0]
    pairs, near, far = pair_masks(poses, 3.0, 20.0)
    assert [tuple(p) for p in pairs[near]] == [(0, 1)]
    assert len(pairs[far]) == 5 and not (near & far).any()


def test_written_poses_read_back(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    poses = np.repeat(np.eye(4)[None], 3, 0)
    poses[:, :3, 3] = rng.normal(size=(3, 3)) * 10
    write_kitti_poses(tmp_path / "poses.txt", poses)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "poses.txt"), poses, atol=1e-6)
