"""Glue: town + route + movables + sensor -> a KITTI-layout sequence on disk (what ``cctnet sim`` runs)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from sim.plan import SequencePlan, plan_sequence, scan_frame
from sim.presets import REVISIT_EXCLUDE_M, REVISIT_RADIUS, SequenceConfig, get_sim_preset
from sim.sensor import Lidar, realistic_sensor
from sim.trajectory import revisits
from sim.writer import SequenceWriter

META_VERSION: int = 1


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
                    density: float | None = None, sensor: str | None = None) -> list[dict[str, Any]]:
    """Write every sequence of a preset, with one tqdm bar over all frames (and optional PNG plots).

    With ``trajectory`` (a KITTI sequence directory with ``poses.txt``, optionally ``calib.txt`` and
    ``times.txt``), one sequence ``00`` is built along those poses with the preset's first configuration.
    ``density`` replaces every sequence's movable-object density (0 = static world), to sweep occlusion.
    ``sensor`` (a LiDAR preset with a datasheet: ``sim.sensor.DATASHEETS``) replaces every sequence's
    sensor with that one's realistic model (``realistic_sensor``), so one world can be seen by several.
    """
    from tqdm import tqdm

    configs = get_sim_preset(name)
    if density is not None:
        if density < 0:
            raise ValueError(f"density must be >= 0, got {density}")
        configs = [replace(c, movables=replace(c.movables, density=density)) for c in configs]
    if sensor is not None:
        configs = [replace(c, sensor=realistic_sensor(sensor)) for c in configs]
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
