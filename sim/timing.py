"""Time the simulator against the issue's targets: one 64-beam scan of >= 100k rays in <= 0.5 s on one
core, a 2,000-frame sequence in <= 15 minutes.

    python -m sim.timing [--preset test] [--frames 40]

Prints the ray count, the median and 90th percentile of the ray casting alone and of a whole frame
(movables + casting + sensor model + .bin write), and the projected time of 2,000 frames.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

TARGET_SCAN_S: float = 0.5
TARGET_SEQUENCE_S: float = 15 * 60.0
SEQUENCE_FRAMES: int = 2000


def main(argv: list[str] | None = None) -> None:
    from sim.plan import plan_sequence, scan_frame
    from sim.presets import get_sim_preset
    from sim.sensor import Lidar
    from sim.writer import SequenceWriter

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="test")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    cfg = get_sim_preset(args.preset)[0]
    t0 = time.perf_counter()
    plan = plan_sequence(cfg, args.seed)
    plan_s = time.perf_counter() - t0
    lidar = Lidar(cfg.sensor)
    frames = np.linspace(0, len(plan.traj) - 1, args.frames).astype(int)
    cast_s, frame_s = [], []
    with tempfile.TemporaryDirectory() as tmp:
        writer = SequenceWriter(tmp)
        for i in frames:
            x, y = plan.traj.xy[i]
            movables, _ = plan.movables.frame(int(i), lidar.config.max_range)
            t = time.perf_counter()
            lidar.cast(plan.town.scene, float(x), float(y), float(plan.z[i]), float(plan.traj.yaw[i]),
                       movables, tilt=plan.tilt(int(i)))
            cast_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            points, _ = scan_frame(plan, lidar, int(i))
            writer.write_scan(int(i), points)
            frame_s.append(time.perf_counter() - t)
    rays = lidar.pattern.n_rays
    print(f"preset {args.preset}: {lidar.spec.beams} beams x {lidar.pattern.columns} columns = {rays} rays; "
          f"town + route + movables planned in {plan_s:.1f} s")
    print(f"ray casting only : median {np.median(cast_s):.3f} s, p90 {np.percentile(cast_s, 90):.3f} s "
          f"(target <= {TARGET_SCAN_S} s)")
    print(f"whole frame      : median {np.median(frame_s):.3f} s, p90 {np.percentile(frame_s, 90):.3f} s")
    projected = plan_s + SEQUENCE_FRAMES * float(np.mean(frame_s))
    print(f"{SEQUENCE_FRAMES} frames projected: {projected / 60:.1f} min "
          f"(target <= {TARGET_SEQUENCE_S / 60:.0f} min)")


if __name__ == "__main__":
    main()
