"""A sequence's plan (town, route with sensor attitude, movables) and the scan of one of its frames.

Planning is cheap (no ray casting); ``sim.generate`` writes the scans of a plan to disk, ``sim.external``
builds plans along recorded trajectories, ``sim.plots`` draws them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.movables import Movables
from sim.presets import SequenceConfig
from sim.scene import STATIC_OBJECT
from sim.sensor import Lidar
from sim.trajectory import Trajectory, drive
from sim.world import Town, generate_town


@dataclass
class SequencePlan:
    """Everything but the scans: the town, the trajectory (with sensor heights) and the movables."""

    config: SequenceConfig
    seed: int
    town: Town
    traj: Trajectory
    z: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    movables: Movables

    def tilt(self, i: int) -> np.ndarray:
        """(3, 3) roll-pitch rotation of frame ``i``: sensor frame -> level frame with the same yaw."""
        return rot_y(float(self.pitch[i])) @ rot_x(float(self.roll[i]))

    def poses(self) -> np.ndarray:
        """(N, 4, 4) LiDAR-to-world poses ``T(x, y, z) Rz(yaw) Ry(pitch) Rx(roll)``."""
        n = len(self.traj)
        poses = np.tile(np.eye(4), (n, 1, 1))
        for i in range(n):
            poses[i, :3, :3] = rot_z(float(self.traj.yaw[i])) @ self.tilt(i)
        poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = self.traj.xy[:, 0], self.traj.xy[:, 1], self.z
        return poses


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def attitude(town: Town, traj: Trajectory, noise_deg: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Pitch and roll (radians) of the car: it follows the sloped ground, plus slow body motion.

    Driving uphill raises the nose (negative pitch about y in the right-handed convention), a ground
    rising to the left rolls the car to the right (positive roll about x).
    """
    from sim.trajectory import _smooth_noise

    g = town.scene.ground
    c, s = np.cos(traj.yaw), np.sin(traj.yaw)
    along = g.gx * c + g.gy * s
    left = -g.gx * s + g.gy * c
    rng = np.random.default_rng([seed, 5])
    n = len(traj)
    noise = np.radians(noise_deg)
    pitch = -np.arctan(along) + noise * _smooth_noise(rng, n, 5.0)
    roll = np.arctan(left) + noise * _smooth_noise(rng, n, 5.0)
    return pitch, roll


def plan_sequence(cfg: SequenceConfig, seed: int) -> SequencePlan:
    """Generate the town, drive the route, spawn the movables (cheap: no ray casting)."""
    town = generate_town(cfg.town, cfg.town_seed + 1000 * seed)
    run_seed = 7919 * seed + cfg.seed_offset
    traj = drive(town, cfg.route, run_seed)
    ground_z = np.asarray(town.scene.ground.height(traj.xy[:, 0], traj.xy[:, 1]), dtype=np.float64)
    z = ground_z + cfg.sensor.mount_height
    pitch, roll = attitude(town, traj, cfg.route.attitude_noise_deg, run_seed)
    return SequencePlan(cfg, seed, town, traj, z, pitch, roll, Movables(town, traj, cfg.movables, run_seed))


def scan_frame(plan: SequencePlan, lidar: Lidar, i: int,
               with_movables: bool = True) -> tuple[np.ndarray, dict]:
    """Scan of frame ``i`` and its stats (movable objects around, points on movables)."""
    movables, count = plan.movables.frame(i, lidar.config.max_range) if with_movables else (None, 0)
    x, y = plan.traj.xy[i]
    hits = lidar.cast(plan.town.scene, float(x), float(y), float(plan.z[i]), float(plan.traj.yaw[i]),
                      movables, tilt=plan.tilt(i))
    rng = np.random.default_rng([plan.seed, plan.config.seed_offset, i, 3])
    points, obj = lidar.measure(hits, rng)
    return points, {"movables": count, "movable_points": int((obj != STATIC_OBJECT).sum())}
