"""KITTI odometry layout reader: one sequence directory behind ``len()`` / ``[i]``.

Layout (``path`` is a sequence directory, e.g. ``.../sequences/00``)::

    velodyne/000000.bin ...   float32 x, y, z, reflectance (model.formats.read_kitti_bin)
    poses.txt                 one 3x4 row-major camera pose per line (camera-to-world)
    calib.txt                 "Tr: 12 numbers" (velodyne-to-camera); P0..P3 ignored
    times.txt                 one timestamp (seconds) per line, optional
    sim_meta.json             optional sidecar written by the simulator (visit ids, movables per frame)

The LiDAR pose is ``Tr^-1 @ P_cam @ Tr`` (the standard conversion used by OverlapNet and successors).
Without ``calib.txt`` the poses are taken as LiDAR poses (Tr = identity).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.formats import read_kitti_bin


class DatasetError(ValueError):
    """A sequence directory is missing files or holds malformed ones."""


@dataclass(frozen=True)
class Frame:
    """One scan: ``points`` (N, 4) float32 in the sensor frame, ``pose`` (4, 4) LiDAR-to-world."""

    points: np.ndarray
    pose: np.ndarray
    timestamp: float


def _read_matrix_rows(path: Path) -> np.ndarray:
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        vals = line.split()
        if len(vals) != 12:
            raise DatasetError(f"{path}:{n}: expected 12 numbers, got {len(vals)}")
        rows.append([float(v) for v in vals])
    mats = np.tile(np.eye(4), (len(rows), 1, 1))
    if rows:
        mats[:, :3, :4] = np.array(rows).reshape(-1, 3, 4)
    return mats


def read_calib_tr(path: Path) -> np.ndarray:
    """The 4x4 velodyne-to-camera transform ``Tr`` of a KITTI ``calib.txt``."""
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            vals = rest.split()
            if len(vals) != 12:
                raise DatasetError(f"{path}: Tr needs 12 numbers, got {len(vals)}")
            tr = np.eye(4)
            tr[:3, :4] = np.array([float(v) for v in vals]).reshape(3, 4)
            return tr
    raise DatasetError(f"{path}: no 'Tr:' line")


def lidar_poses(cam_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """LiDAR-to-world poses from KITTI camera poses: ``Tr^-1 @ P_cam @ Tr``."""
    return np.linalg.inv(tr) @ cam_poses @ tr


def read_kitti_poses(poses_file: Path | str, calib_file: Path | str | None = None) -> np.ndarray:
    """(N, 4, 4) LiDAR-to-world poses from a KITTI ``poses.txt`` (and ``calib.txt``, else Tr = I)."""
    cam = _read_matrix_rows(Path(poses_file))
    tr = read_calib_tr(Path(calib_file)) if calib_file is not None else np.eye(4)
    return lidar_poses(cam, tr)


class KittiSequence:
    """A KITTI-layout sequence. ``seq[i]`` reads scan ``i`` lazily; poses and times are loaded up front."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        velodyne = self.path / "velodyne"
        if not velodyne.is_dir():
            raise DatasetError(f"{self.path}: no velodyne/ directory")
        self.scan_files = sorted(velodyne.glob("*.bin"))
        poses_file = self.path / "poses.txt"
        if not poses_file.is_file():
            raise DatasetError(f"{self.path}: no poses.txt")
        cam = _read_matrix_rows(poses_file)
        if len(cam) != len(self.scan_files):
            raise DatasetError(f"{self.path}: {len(self.scan_files)} scans but {len(cam)} poses")
        calib = self.path / "calib.txt"
        self.tr = read_calib_tr(calib) if calib.is_file() else np.eye(4)
        self.poses = lidar_poses(cam, self.tr)
        times = self.path / "times.txt"
        if times.is_file():
            self.times = np.array([float(t) for t in times.read_text().split()], dtype=np.float64)
            if len(self.times) != len(self.scan_files):
                raise DatasetError(f"{self.path}: {len(self.scan_files)} scans but {len(self.times)} times")
        else:
            self.times = np.arange(len(self.scan_files), dtype=np.float64)
        meta = self.path / "sim_meta.json"
        self.meta: dict[str, Any] | None = json.loads(meta.read_text()) if meta.is_file() else None

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for a sequence of {len(self)}")
        return Frame(read_kitti_bin(self.scan_files[i]), self.poses[i], float(self.times[i]))

    def frame_meta(self, key: str) -> np.ndarray | None:
        """A per-frame field of the simulator's sidecar (e.g. ``visit``, ``movables``), or None."""
        if self.meta is None or key not in self.meta.get("frames", {}):
            return None
        return np.asarray(self.meta["frames"][key])
