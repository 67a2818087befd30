"""model.datasets.KittiSequence on hand-made KITTI-layout directories."""

import json
import math

import numpy as np
import pytest

from model.datasets import DatasetError, KittiSequence, lidar_poses, read_calib_tr

# KITTI-style velodyne-to-camera: camera x = -lidar y, camera y = -lidar z, camera z = lidar x.
TR = np.array([[0.0, -1.0, 0.0, 0.1], [0.0, 0.0, -1.0, -0.2], [1.0, 0.0, 0.0, -0.3], [0.0, 0.0, 0.0, 1.0]])


def _row(m: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in m[:3, :4].reshape(-1))


def _lidar_pose(x: float, y: float, yaw: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:3, 3] = [x, y, 1.73]
    return pose


def _write_sequence(root, lidar, n_scans=None, calib=True, times=True, meta=None):
    (root / "velodyne").mkdir(parents=True)
    for i in range(len(lidar) if n_scans is None else n_scans):
        pts = np.array([[i, 1.0, 2.0, 0.5], [3.0, 4.0, 5.0, 0.25]], dtype="<f4")
        (root / "velodyne" / f"{i:06d}.bin").write_bytes(pts.tobytes())
    cam = [TR @ p @ np.linalg.inv(TR) for p in lidar]
    (root / "poses.txt").write_text("".join(_row(c) + "\n" for c in cam))
    if calib:
        (root / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + _row(TR) + "\n")
    if times:
        (root / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(len(lidar))))
    if meta is not None:
        (root / "sim_meta.json").write_text(json.dumps(meta))
    return root


def test_reads_scans_poses_times_and_meta(tmp_path):
    lidar = [_lidar_pose(0, 0, 0), _lidar_pose(5, 1, 0.5), _lidar_pose(9, 3, 1.0)]
    meta = {"frames": {"visit": [0, 0, 1], "movables": [3, 4, 0]}}
    seq = KittiSequence(_write_sequence(tmp_path / "00", lidar, meta=meta))
    assert len(seq) == 3
    np.testing.assert_allclose(seq.poses, np.stack(lidar), atol=1e-12)
    frame = seq[1]
    assert frame.points.dtype == np.float32 and frame.points.shape == (2, 4)
    assert frame.points[0, 0] == 1.0
    np.testing.assert_allclose(frame.pose, lidar[1], atol=1e-12)
    assert frame.timestamp == pytest.approx(0.1)
    assert seq[-1].timestamp == pytest.approx(0.2)
    np.testing.assert_array_equal(seq.frame_meta("visit"), [0, 0, 1])
    assert seq.frame_meta("nonexistent") is None
    with pytest.raises(IndexError):
        seq[3]


def test_lidar_pose_conversion_known_value():
    """A camera pose that moves 2 m along camera z (forward) is a LiDAR pose moving 2 m along lidar x."""
    cam = np.eye(4)
    cam[2, 3] = 2.0
    lidar = lidar_poses(cam[None], TR)[0]
    np.testing.assert_allclose(lidar[:3, 3], [2.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(lidar[:3, :3], np.eye(3), atol=1e-12)


def test_without_calib_and_times_poses_are_lidar_poses(tmp_path):
    lidar = [_lidar_pose(1, 2, 0.3), _lidar_pose(2, 2, 0.3)]
    root = _write_sequence(tmp_path / "00", lidar, calib=False, times=False)
    # Without calib.txt, Tr = I: the file's poses are returned as they are (here TR P TR^-1).
    seq = KittiSequence(root)
    np.testing.assert_allclose(seq.poses[0], TR @ lidar[0] @ np.linalg.inv(TR), atol=1e-12)
    np.testing.assert_array_equal(seq.times, [0.0, 1.0])
    assert seq.meta is None


def test_errors(tmp_path):
    with pytest.raises(DatasetError, match="no velodyne"):
        KittiSequence(tmp_path)
    lidar = [_lidar_pose(0, 0, 0), _lidar_pose(1, 0, 0)]
    root = _write_sequence(tmp_path / "a", lidar, n_scans=3)
    with pytest.raises(DatasetError, match="3 scans but 2 poses"):
        KittiSequence(root)
    root = _write_sequence(tmp_path / "b", lidar)
    (root / "poses.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="expected 12 numbers"):
        KittiSequence(root)
    root = _write_sequence(tmp_path / "c", lidar)
    (root / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(DatasetError, match="no 'Tr:' line"):
        read_calib_tr(root / "calib.txt")
    root = _write_sequence(tmp_path / "d", lidar)
    (root / "times.txt").write_text("0.0\n")
    with pytest.raises(DatasetError, match="2 scans but 1 times"):
        KittiSequence(root)
