"""LiDAR odometry poses for a KITTI-layout sequence that has scans but no poses (``kitti_raw_0005``).

KISS-ICP (the ``odometry`` extra: ``pip install -e '.[odometry]'``) registers each scan to its local map; the
poses it returns are written as ``poses.txt`` (sensor frame, 3x4 row-major, first pose the identity) next
to the scans, so that ``model.overlap`` can label pairs and ``cctnet eval`` / ``cctnet train`` read the
sequence like any other. The sequence's ``calib.txt`` must hold an identity ``Tr`` (``to_kitti.py``
writes one), since the poses are those of the LiDAR itself.

    python -m scripts.real_odometry datasets/generalise/real/kitti_raw_0005/sequences/00
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

MAX_RANGE_M: float = 100.0
MIN_RANGE_M: float = 3.0  # drops the ego vehicle's own returns


def odometry(scans: list[np.ndarray], max_range: float = MAX_RANGE_M,
             min_range: float = MIN_RANGE_M) -> np.ndarray:
    """(N, 4, 4) poses of consecutive scans ((M, 3) float64 points each) in the first scan's frame."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    config = KISSConfig()
    config.data.max_range, config.data.min_range, config.data.deskew = max_range, min_range, False
    config.mapping.voxel_size = max_range / 100.0
    icp = KissICP(config)
    poses = []
    for points in scans:
        icp.register_frame(np.ascontiguousarray(points, dtype=np.float64), np.zeros(len(points)))
        poses.append(icp.last_pose.copy())
    return np.stack(poses)


def write_kitti_poses(path: Path, poses: np.ndarray) -> None:
    """3x4 row-major, one line a frame (KITTI odometry ``poses.txt``)."""
    lines = [" ".join(f"{v:.9e}" for v in p[:3].reshape(-1)) for p in poses]
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sequence", help="KITTI-layout sequence directory (velodyne/*.bin, calib.txt)")
    args = parser.parse_args()
    seq = Path(args.sequence)
    files = sorted((seq / "velodyne").glob("*.bin"))
    if not files:
        raise SystemExit(f"no scans under {seq / 'velodyne'}")
    scans = [np.fromfile(f, dtype=np.float32).reshape(-1, 4)[:, :3] for f in files]
    poses = odometry(scans)
    write_kitti_poses(seq / "poses.txt", poses)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    print(f"{len(poses)} poses -> {seq / 'poses.txt'}: path {steps.sum():.1f} m, "
          f"step median {np.median(steps):.2f} m, max {steps.max():.2f} m")


if __name__ == "__main__":
    main()
