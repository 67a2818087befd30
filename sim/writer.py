"""KITTI odometry layout on disk: ``sequences/NN/velodyne/NNNNNN.bin``, ``poses.txt``, ``calib.txt``,
``times.txt``, plus the simulator's sidecar ``sim_meta.json`` (nothing of it is in the scans).

KITTI stores *camera* poses; the LiDAR pose is ``Tr^-1 @ P_cam @ Tr`` with ``Tr`` the velodyne-to-camera
transform of ``calib.txt``. We write ``P_cam = Tr @ P_lidar @ Tr^-1`` so that the standard conversion
(``model.datasets``) returns the true LiDAR poses.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

# Velodyne-to-camera extrinsics close to KITTI's: camera x right, y down, z forward; small lever arm.
TR_VELO_TO_CAM: np.ndarray = np.array([
    [0.0, -1.0, 0.0, 0.0],
    [0.0, 0.0, -1.0, -0.08],
    [1.0, 0.0, 0.0, -0.27],
    [0.0, 0.0, 0.0, 1.0],
])
# A KITTI-like rectified projection matrix (only written so that calib.txt looks like KITTI's).
P_RECT: np.ndarray = np.array([[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0],
                               [0.0, 0.0, 1.0, 0.0]])
META_NAME: str = "sim_meta.json"


def _row(m: np.ndarray) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(m)[:3, :4].reshape(-1))


class SequenceWriter:
    """Writes one sequence directory; frames one by one, then the pose, time and meta files."""

    def __init__(self, root: Path | str, sequence: str = "00") -> None:
        self.dir = Path(root) / "sequences" / sequence
        self.velodyne = self.dir / "velodyne"
        self.velodyne.mkdir(parents=True, exist_ok=True)

    def write_scan(self, index: int, points: np.ndarray) -> None:
        pts = np.asarray(points, dtype="<f4")
        if pts.ndim != 2 or pts.shape[1] != 4:
            raise ValueError(f"a scan must be (N, 4) x, y, z, intensity; got {pts.shape}")
        (self.velodyne / f"{index:06d}.bin").write_bytes(pts.tobytes())

    def finish(self, lidar_poses: np.ndarray, times: np.ndarray, meta: dict[str, Any]) -> None:
        tr, tr_inv = TR_VELO_TO_CAM, np.linalg.inv(TR_VELO_TO_CAM)
        with open(self.dir / "poses.txt", "w") as f:
            for pose in lidar_poses:
                f.write(_row(tr @ pose @ tr_inv) + "\n")
        with open(self.dir / "calib.txt", "w") as f:
            for k in range(4):
                f.write(f"P{k}: {_row(P_RECT)}\n")
            f.write(f"Tr: {_row(TR_VELO_TO_CAM)}\n")
        with open(self.dir / "times.txt", "w") as f:
            for t in times:
                f.write(f"{t:.6e}\n")
        (self.dir / META_NAME).write_text(json.dumps(meta, indent=1))
