"""Glue: town + route + movables + sensor -> a KITTI-layout sequence on disk (what ``cctnet sim`` runs)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.movables import Movables
from sim.presets import REVISIT_EXCLUDE_M, REVISIT_RADIUS, SequenceConfig, get_sim_preset
from sim.scene import STATIC_OBJECT
from sim.sensor import Lidar
from sim.trajectory import Trajectory, drive, revisits
from sim.world import Town, generate_town
from sim.writer import SequenceWriter

META_VERSION: int = 1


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


def sequence_meta(plan: SequencePlan, stats: list[dict]) -> dict[str, Any]:
    traj = plan.traj
    of, rev = revisits(traj.xy, traj.yaw, traj.s, REVISIT_RADIUS, REVISIT_EXCLUDE_M)
    return {
        "version": META_VERSION,
        "sequence": plan.config.name,
        "seed": plan.seed,
        "config": {"town": plan.config.town.to_dict(), "route": plan.config.route.to_dict(),
                   "movables": plan.config.movables.to_dict(), "sensor": plan.config.sensor.to_dict(),
                   "town_seed": plan.config.town_seed, "seed_offset": plan.config.seed_offset},
        "legs": list(traj.leg_kinds),
        "revisit_radius_m": REVISIT_RADIUS,
        "revisit_exclude_m": REVISIT_EXCLUDE_M,
        "summary": {"frames": len(traj), "revisit_share": float((of >= 0).mean()) if len(traj) else 0.0,
                    "reverse_revisit_share": float(rev.mean()) if len(traj) else 0.0,
                    "path_length_m": float(traj.s[-1]) if len(traj) else 0.0},
        "frames": {
            "visit": traj.leg.tolist(),
            "leg_kind": [traj.leg_kinds[k] for k in traj.leg],
            "movables": [s["movables"] for s in stats],
            "movable_points": [s["movable_points"] for s in stats],
            "points": [s["points"] for s in stats],
            "revisit_of": of.tolist(),
            "revisit_reverse": rev.tolist(),
        },
    }


def generate_sequence(cfg: SequenceConfig, seed: int, out: Path | str,
                      progress: Callable[[int], None] | None = None, plan: SequencePlan | None = None
                      ) -> dict[str, Any]:
    """Write one sequence under ``out/sequences/<name>/``; returns its sidecar."""
    plan = plan if plan is not None else plan_sequence(cfg, seed)
    lidar = Lidar(cfg.sensor)
    writer = SequenceWriter(out, cfg.name)
    stats = []
    for i in range(len(plan.traj)):
        points, st = scan_frame(plan, lidar, i)
        st["points"] = len(points)
        writer.write_scan(i, points)
        stats.append(st)
        if progress is not None:
            progress(1)
    meta = sequence_meta(plan, stats)
    times = np.arange(len(plan.traj)) * plan.traj.frame_dt
    writer.finish(plan.poses(), times, meta)
    return meta


def generate_preset(name: str, seed: int, out: Path | str, show_progress: bool = True,
                    plots: bool = False, trajectory: Path | str | None = None,
                    density: float | None = None) -> list[dict[str, Any]]:
    """Write every sequence of a preset, with one tqdm bar over all frames (and optional PNG plots).

    With ``trajectory`` (a KITTI sequence directory with ``poses.txt``, optionally ``calib.txt`` and
    ``times.txt``), one sequence ``00`` is built along those poses with the preset's first configuration.
    ``density`` replaces every sequence's movable-object density (0 = static world), to sweep occlusion.
    """
    from tqdm import tqdm

    configs = get_sim_preset(name)
    if density is not None:
        if density < 0:
            raise ValueError(f"density must be >= 0, got {density}")
        configs = [replace(c, movables=replace(c.movables, density=density)) for c in configs]
    if trajectory is not None:
        from sim.external import plan_from_kitti

        configs = [replace(configs[0], name="00")]
        plans = [plan_from_kitti(trajectory, configs[0], seed)]
    else:
        plans = [plan_sequence(c, seed) for c in configs]
    metas = []
    with tqdm(total=sum(len(p.traj) for p in plans), desc=f"sim {name}", unit="frame",
              disable=not show_progress) as bar:
        for cfg, plan in zip(configs, plans, strict=True):
            bar.set_postfix_str(f"sequence {cfg.name}")
            metas.append(generate_sequence(cfg, seed, out, bar.update, plan))
            if plots:
                from sim.plots import plot_frame_movables, plot_world

                plot_world(plan, Path(out) / f"world_{cfg.name}.png")
                busiest = int(np.argmax(metas[-1]["frames"]["movable_points"]))
                plot_frame_movables(plan, Lidar(cfg.sensor), busiest, Path(out) / f"frame_{cfg.name}.png")
    return metas
