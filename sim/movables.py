"""Movable objects: parked cars that change between visits, and cars and pedestrians passing the sensor.

* Parked cars: every free parking slot of the town is occupied on a visit (a leg of the route) with
  probability ``parked_prob``, shifted along the curb; the draw depends on (seed, visit), so the same
  street looks different on the next visit but stays consistent within one.
* Agents: cars leading the ego car in its lane, oncoming cars in the other lane, pedestrians on both
  sidewalks. Each appears near the ego car at a random frame and moves along the road for a while in
  world coordinates (so consecutive frames agree); they pass within metres of the sensor and hide many
  columns of the range image.

``density`` scales every rate, so an experiment can sweep occlusion from none (0) upwards.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from sim.materials import mid
from sim.scene import Ground, PrimitiveBuilder, Scene
from sim.trajectory import Trajectory
from sim.world import Town, add_car

AGENT_KINDS: tuple[str, ...] = ("lead_car", "oncoming_car", "pedestrian")
# Object ids of agents start here; parked cars use their slot index.
AGENT_ID_BASE: int = 1_000_000
# Heading change (cosine) along the path beyond which an agent is taken to have passed a U-turn (120 deg).
U_TURN_COS: float = -0.5
# No agent centre comes closer than this to the sensor (metres): the ego car is 4.6 m x 1.8 m.
EGO_CLEARANCE: float = 3.0


@dataclass(frozen=True)
class MovablesConfig:
    """Args:
        density: multiplies the parked occupancy and the agent rates (0 disables all movables).
        parked_prob: chance that a free slot holds a car on a given visit.
        parked_shift: max shift of a parked car along the curb, metres.
        agents_per_100_frames: expected (lead car, oncoming car, pedestrian) agents per 100 frames.
        agent_seconds: how long an agent stays around, seconds.
        lead_gap: (low, high) distance of a lead car ahead of the ego car (sensor to car centre), metres;
            a lead car drifts closer or farther but never nearer than the low end.
        oncoming_speed: metres per second of oncoming cars.
        pedestrian_speed: metres per second.
    """

    density: float = 1.0
    parked_prob: float = 0.5
    parked_shift: float = 0.8
    agents_per_100_frames: tuple[float, float, float] = (2.0, 4.0, 4.0)
    agent_seconds: float = 6.0
    lead_gap: tuple[float, float] = (8.0, 16.0)
    oncoming_speed: float = 10.0
    pedestrian_speed: float = 1.3

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Agent:
    kind: str
    frame0: int
    frames: int
    offset: float  # along-path offset at frame0 (metres)
    speed: float  # along-path speed relative to the world, metres per second (ego-relative for lead cars)
    lateral: float  # metres to the left of the driven path
    seed: int


class Movables:
    """All movables of one sequence; ``frame(i)`` gives the primitives present at frame ``i``."""

    def __init__(self, town: Town, traj: Trajectory, cfg: MovablesConfig, seed: int) -> None:
        from scipy.spatial import cKDTree

        self.town, self.traj, self.cfg, self.seed = town, traj, cfg, seed
        self.slots = town.parking_slots
        self._slot_tree = cKDTree(self.slots[:, :2]) if len(self.slots) else None
        self._visits: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.agents = self._spawn_agents()

    def visit_parking(self, visit: int) -> tuple[np.ndarray, np.ndarray]:
        """(occupied mask over slots, shift along the curb) for a visit; deterministic per (seed, visit)."""
        if visit not in self._visits:
            rng = np.random.default_rng([self.seed, visit, 7])
            p = min(self.cfg.parked_prob * self.cfg.density, 1.0)
            occupied = rng.random(len(self.slots)) < p
            shift = rng.uniform(-1, 1, len(self.slots)) * self.cfg.parked_shift
            self._visits[visit] = (occupied, shift)
        return self._visits[visit]

    def _spawn_agents(self) -> list[Agent]:
        rng = np.random.default_rng([self.seed, 11])
        n = len(self.traj)
        dur = max(int(round(self.cfg.agent_seconds / self.traj.frame_dt)), 1)
        curb = self.town.curb_offset
        lane = 0.5 * self.town.config.road_half_width  # the ego drives in the middle of the right lane
        sidewalk = curb + 0.5 * self.town.config.sidewalk_width
        agents = []
        for kind, rate in zip(AGENT_KINDS, self.cfg.agents_per_100_frames, strict=True):
            count = rng.poisson(rate * self.cfg.density * n / 100.0)
            for f0 in np.sort(rng.integers(0, max(n, 1), count)):
                if kind == "lead_car":
                    a = Agent(kind, int(f0), dur, rng.uniform(*self.cfg.lead_gap), rng.uniform(-1.5, 1.5),
                              0.0, int(rng.integers(1 << 30)))
                elif kind == "oncoming_car":
                    ahead = self.cfg.oncoming_speed * self.cfg.agent_seconds * 0.5
                    a = Agent(kind, int(f0), dur, ahead, -self.cfg.oncoming_speed, 2 * lane,
                              int(rng.integers(1 << 30)))
                else:
                    side = rng.choice([-1.0, 1.0])
                    lateral = -(sidewalk - lane) if side < 0 else sidewalk + lane
                    a = Agent(kind, int(f0), dur, rng.uniform(-10, 25),
                              rng.choice([-1.0, 1.0]) * self.cfg.pedestrian_speed,
                              lateral + rng.normal(0, 0.4), int(rng.integers(1 << 30)))
                agents.append(a)
        return agents

    def _agent_pose(self, a: Agent, i: int) -> tuple[np.ndarray, float] | None:
        if not a.frame0 <= i < a.frame0 + a.frames:
            return None
        dt = (i - a.frame0) * self.traj.frame_dt
        if a.kind == "lead_car":
            s = self.traj.s[i] + max(a.offset + a.speed * dt, self.cfg.lead_gap[0])
        else:
            s = self.traj.s[a.frame0] + a.offset + a.speed * dt
        if not 0.0 <= s <= self.traj.path_s[-1]:
            return None
        p, heading = self.traj.path_at(np.array([s]))
        # An agent follows the ego's path; past a U-turn of that path (dead end, loop -> reverse loop) it
        # would land in the other lane, so it leaves the scene there.
        s0 = self.traj.s[a.frame0] + a.offset
        _, heading0 = self.traj.path_at(np.array([s0]))
        if math.cos(float(heading[0] - heading0[0])) < U_TURN_COS:
            return None
        left = np.array([-math.sin(heading[0]), math.cos(heading[0])])
        yaw = float(heading[0]) + (math.pi if a.speed < 0 and a.kind == "oncoming_car" else 0.0)
        xy = p[0] + left * a.lateral
        # After the ego's own U-turn an agent can end up in the ego's lane: it is not drawn where it would
        # stand on the ego car.
        if math.hypot(xy[0] - self.traj.xy[i, 0], xy[1] - self.traj.xy[i, 1]) < EGO_CLEARANCE:
            return None
        return xy, yaw

    def frame(self, i: int, max_range: float) -> tuple[Scene, int]:
        """Movable primitives around frame ``i`` (within ``max_range`` of the sensor) and their count."""
        b = PrimitiveBuilder()
        ground: Ground = self.town.scene.ground
        x, y = self.traj.xy[i]
        count = 0
        if self._slot_tree is not None and self.cfg.density > 0:
            occupied, shift = self.visit_parking(int(self.traj.leg[i]))
            for k in self._slot_tree.query_ball_point([x, y], max_range):
                if not occupied[k]:
                    continue
                sx, sy, yaw = self.slots[k]
                cx, cy = sx + shift[k] * math.cos(yaw), sy + shift[k] * math.sin(yaw)
                rng = np.random.default_rng([self.seed, int(self.traj.leg[i]), k])
                add_car(b, cx, cy, yaw, float(ground.height(cx, cy)), int(k), rng)
                count += 1
        for n, a in enumerate(self.agents):
            pose = self._agent_pose(a, i)
            if pose is None:
                continue
            (cx, cy), yaw = pose
            if math.hypot(cx - x, cy - y) > max_range:
                continue
            rng = np.random.default_rng(a.seed)
            gz = float(ground.height(cx, cy))
            if a.kind == "pedestrian":
                b.cylinder(cx, cy, gz, gz + rng.uniform(1.55, 1.9), rng.uniform(0.2, 0.3), mid("clothing"),
                           AGENT_ID_BASE + n)
            else:
                add_car(b, cx, cy, yaw, gz, AGENT_ID_BASE + n, rng)
            count += 1
        return b.scene(ground), count
