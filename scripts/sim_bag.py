"""A simulated drive as a ROS bag, to try ``cctnet replay`` without a robot: the simulator's ``tiny`` town
driven twice round the same loop (so the second lap closes loops with the first), PointCloud2 scans in the
sensor frame plus nav_msgs/Odometry, as a ROS 1 bag or a ROS 2 bag (sqlite3 or mcap).

    python scripts/sim_bag.py --kind mcap --out sim_drive    # then: cctnet replay sim_drive --topic /points
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

SPEED_M_PER_FRAME = 3.0
COLUMNS = 900
FRAME_DT_S = 0.1
START_S = 1000.0


def drive(speed_m: float = SPEED_M_PER_FRAME, columns: int = COLUMNS, seed: int = 0
          ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Two laps of the tiny town without traffic: (N, 4) sensor-frame scans and 4x4 world poses."""
    from sim.plan import plan_sequence, rot_z, scan_frame
    from sim.presets import get_sim_preset
    from sim.sensor import Lidar, SensorConfig

    cfg = get_sim_preset("tiny")[0]
    cfg = replace(cfg, route=replace(cfg.route, legs=("loop", "loop"), speed=(speed_m, speed_m)))
    plan = plan_sequence(cfg, seed)
    lidar = Lidar(SensorConfig(preset="HDL-64E", columns=columns))
    scans, poses = [], []
    for i in range(len(plan.traj.xy)):
        scans.append(scan_frame(plan, lidar, i, with_movables=False)[0])
        m = np.eye(4)
        m[:3, :3] = rot_z(float(plan.traj.yaw[i]))
        m[:2, 3] = plan.traj.xy[i]
        poses.append(m)
    return scans, poses


def main(argv: list[str] | None = None) -> None:
    from model.pointcloud2 import make_cloud
    from service.ros.bag_writer import BAG_KINDS, write_bag

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", choices=BAG_KINDS, default="mcap")
    ap.add_argument("--out", type=Path, required=True, help="bag path (ROS 2: a directory; ROS 1: .bag)")
    ap.add_argument("--speed", type=float, default=SPEED_M_PER_FRAME, help="metres per frame (10 Hz)")
    ap.add_argument("--columns", type=int, default=COLUMNS, help="firings per revolution")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    scans, poses = drive(args.speed, args.columns, args.seed)
    stamps = [START_S + FRAME_DT_S * i for i in range(len(scans))]
    path = write_bag(args.out, args.kind, [make_cloud(p) for p in scans], stamps, poses)
    print(f"wrote {path}: {len(scans)} scans on /points, odometry on /odom")


if __name__ == "__main__":
    main()
