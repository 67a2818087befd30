"""Drives over a town's road graph: loops forward and in reverse, excursions, frames about 1 m apart.

A route is a list of legs: ``loop`` (around a rectangle of blocks), ``loop_rev`` (the same loop driven
the other way), ``excursion`` (a random drive that prefers new streets, U-turns at dead ends, and comes
back to the loop's start). Each traversed link is offset into the right-hand lane, the joined path is
smoothed (round corners, U-turns at dead ends), then sampled with a slowly varying speed, a lateral
lane wander and yaw noise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from sim.world import RoadGraph, Town, polyline_frames

LEG_KINDS: tuple[str, ...] = ("loop", "loop_rev", "excursion")
# Resampling step (metres) of the dense driven path.
PATH_STEP: float = 0.5


@dataclass(frozen=True)
class RouteConfig:
    """Args:
        legs: sequence of leg kinds (see module docstring).
        loop_blocks: the loop goes around (kx, ky) blocks.
        loop_origin: grid corner (i, j) where the loop starts; None: centred in the town.
        excursion_length: metres driven on an excursion before heading back.
        speed: (low, high) metres per frame (10 Hz: 0.8-1.3 m/frame is 29-47 km/h).
        speed_period: metres over which the speed drifts.
        lane_offset: metres to the right of the centreline.
        lane_wander: std of the slow lateral wander, metres.
        yaw_noise_deg: std of the heading noise, degrees.
        smoothing: Gaussian smoothing of the path (corner radius scale), metres.
        frame_dt: seconds between frames.
        attitude_noise_deg: std of the car body's slow pitch and roll on top of the ground slope.
    """

    legs: tuple[str, ...] = ("loop", "excursion", "loop_rev")
    loop_blocks: tuple[int, int] = (1, 1)
    loop_origin: tuple[int, int] | None = None
    excursion_length: float = 300.0
    speed: tuple[float, float] = (0.8, 1.3)
    speed_period: float = 60.0
    lane_offset: float = 1.8
    lane_wander: float = 0.3
    yaw_noise_deg: float = 1.0
    smoothing: float = 3.0
    frame_dt: float = 0.1
    attitude_noise_deg: float = 0.4

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Trajectory:
    """Per frame: ``xy`` (N, 2), ``yaw`` (N,) heading of the sensor, ``leg`` (N,) leg index, ``s`` (N,) arc
    length along ``path`` (M, 2), the dense lane-offset driven path, with its arc length ``path_s``."""

    xy: np.ndarray
    yaw: np.ndarray
    leg: np.ndarray
    s: np.ndarray
    path: np.ndarray
    path_s: np.ndarray
    leg_kinds: tuple[str, ...]
    frame_dt: float

    def __len__(self) -> int:
        return len(self.xy)

    def path_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and headings on the driven path at arc lengths ``s`` (clamped to the path)."""
        s = np.clip(s, 0.0, self.path_s[-1])
        x = np.interp(s, self.path_s, self.path[:, 0])
        y = np.interp(s, self.path_s, self.path[:, 1])
        d = np.gradient(self.path, axis=0)
        heading = np.arctan2(np.interp(s, self.path_s, d[:, 1]), np.interp(s, self.path_s, d[:, 0]))
        return np.stack([x, y], axis=-1), heading


def _adjacency(graph: RoadGraph) -> list[list[tuple[int, int]]]:
    adj: list[list[tuple[int, int]]] = [[] for _ in range(len(graph.nodes))]
    for k, (u, v) in enumerate(graph.edges):
        adj[u].append((v, k))
        adj[v].append((u, k))
    return adj


def _edge_lengths(graph: RoadGraph) -> np.ndarray:
    return np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in graph.polylines])


def shortest_path(graph: RoadGraph, a: int, b: int) -> list[int]:
    """Node sequence of the shortest drive from ``a`` to ``b``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    lengths = _edge_lengths(graph)
    u = np.array([e[0] for e in graph.edges])
    v = np.array([e[1] for e in graph.edges])
    n = len(graph.nodes)
    mat = coo_matrix((np.concatenate([lengths, lengths]), (np.concatenate([u, v]), np.concatenate([v, u]))),
                     shape=(n, n)).tocsr()
    _, pred = dijkstra(mat, indices=a, return_predecessors=True)
    if a != b and pred[b] < 0:
        raise ValueError(f"node {b} is not reachable from {a}")
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def loop_nodes(town: Town, cfg: RouteConfig) -> list[int]:
    """Closed node sequence (first == last) around ``cfg.loop_blocks`` blocks."""
    kx, ky = cfg.loop_blocks
    tc = town.config
    if not (1 <= kx <= tc.blocks_x and 1 <= ky <= tc.blocks_y):
        raise ValueError(f"loop_blocks {cfg.loop_blocks} does not fit a {tc.blocks_x}x{tc.blocks_y} town")
    ids = town.graph.grid_ids
    if cfg.loop_origin is not None:
        i0, j0 = cfg.loop_origin
    else:
        i0, j0 = _intact_loop_origin(town, kx, ky)
    corners = [ids[(i0, j0)], ids[(i0 + kx, j0)], ids[(i0 + kx, j0 + ky)], ids[(i0, j0 + ky)], ids[(i0, j0)]]
    nodes = [corners[0]]
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        nodes += shortest_path(town.graph, a, b)[1:]
    return nodes


def _intact_loop_origin(town: Town, kx: int, ky: int) -> tuple[int, int]:
    """The grid corner closest to the town centre whose kx-by-ky block perimeter has all its links, so
    that the loop is a real loop (falls back to the centre if there is none)."""
    tc = town.config
    ids = town.graph.grid_ids
    links = {frozenset(e) for e in town.graph.edges}
    centre = ((tc.blocks_x - kx) / 2.0, (tc.blocks_y - ky) / 2.0)
    options = sorted(((i, j) for i in range(tc.blocks_x - kx + 1) for j in range(tc.blocks_y - ky + 1)),
                     key=lambda ij: (ij[0] - centre[0]) ** 2 + (ij[1] - centre[1]) ** 2)
    for i0, j0 in options:
        ring = [(i0 + a, j0) for a in range(kx)] + [(i0 + kx, j0 + b) for b in range(ky)]
        ring += [(i0 + kx - a, j0 + ky) for a in range(kx)] + [(i0, j0 + ky - b) for b in range(ky)]
        ring.append(ring[0])
        if all(frozenset((ids[p], ids[q])) in links for p, q in zip(ring[:-1], ring[1:], strict=True)):
            return i0, j0
    return int(centre[0]), int(centre[1])


def _excursion(graph: RoadGraph, start: int, length: float, rng: np.random.Generator) -> list[int]:
    adj = _adjacency(graph)
    lengths = _edge_lengths(graph)
    nodes, used, driven, prev = [start], set(), 0.0, -1
    while driven < length:
        here = nodes[-1]
        options = [(w, k) for w, k in adj[here] if w != prev] or adj[here]
        fresh = [o for o in options if o[1] not in used]
        w, k = (fresh or options)[int(rng.integers(len(fresh or options)))]
        used.add(k)
        driven += lengths[k]
        prev = here
        nodes.append(w)
    return nodes + shortest_path(graph, nodes[-1], start)[1:]


def _edge_polyline(graph: RoadGraph, a: int, b: int) -> np.ndarray:
    """Polyline of the link a -> b (shortest one if several)."""
    best = None
    for k, (u, v) in enumerate(graph.edges):
        if (u, v) == (a, b) or (u, v) == (b, a):
            p = graph.polylines[k] if (u, v) == (a, b) else graph.polylines[k][::-1]
            if best is None or len(p) < len(best):
                best = p
    if best is None:
        raise ValueError(f"no link between nodes {a} and {b}")
    return best


def _lane_path(graph: RoadGraph, nodes: list[int], lane_offset: float) -> np.ndarray:
    parts = []
    for a, b in zip(nodes[:-1], nodes[1:], strict=True):
        poly = _edge_polyline(graph, a, b)
        _, _, normal = polyline_frames(poly)
        parts.append(poly - normal * lane_offset)
    return np.concatenate(parts)


def plan_route(town: Town, cfg: RouteConfig, rng: np.random.Generator) -> tuple[list[list[int]], list[str]]:
    """Node sequences of the legs of ``cfg.legs``."""
    loop = loop_nodes(town, cfg)
    legs = []
    for kind in cfg.legs:
        if kind == "loop":
            legs.append(loop)
        elif kind == "loop_rev":
            legs.append(loop[::-1])
        elif kind == "excursion":
            legs.append(_excursion(town.graph, loop[0], cfg.excursion_length, rng))
        else:
            raise ValueError(f"unknown leg kind {kind!r}; known: {', '.join(LEG_KINDS)}")
    return legs, list(cfg.legs)


def _smooth_noise(rng: np.random.Generator, n: int, corr: float) -> np.ndarray:
    """Unit-variance noise correlated over ``corr`` samples (Gaussian-filtered white noise)."""
    from scipy.ndimage import gaussian_filter1d

    if n == 0:
        return np.zeros(0)
    x = gaussian_filter1d(rng.normal(size=n + int(6 * corr)), max(corr, 1e-3), mode="wrap")[: n]
    return x / max(float(x.std()), 1e-9)


def drive(town: Town, cfg: RouteConfig, seed: int) -> Trajectory:
    """Plan the route and sample frames along it."""
    from scipy.ndimage import gaussian_filter1d

    from sim.world import _resample

    rng = np.random.default_rng(seed)
    legs, kinds = plan_route(town, cfg, rng)
    paths, leg_of = [], []
    for k, nodes in enumerate(legs):
        p = _resample(_lane_path(town.graph, nodes, cfg.lane_offset), PATH_STEP)
        paths.append(p if not paths else p[1:])
        leg_of.append(np.full(len(paths[-1]), k))
    path = np.concatenate(paths)
    leg_dense = np.concatenate(leg_of)
    path = gaussian_filter1d(path, cfg.smoothing / PATH_STEP, axis=0, mode="nearest")
    path_s, tan, normal = polyline_frames(path)
    # Speed profile: frames at s_{k+1} = s_k + v_k, v drifting smoothly within cfg.speed.
    mean_v = 0.5 * (cfg.speed[0] + cfg.speed[1])
    n_est = int(path_s[-1] / cfg.speed[0]) + 2
    drift = np.tanh(_smooth_noise(rng, n_est, cfg.speed_period / mean_v))
    v = mean_v + 0.5 * (cfg.speed[1] - cfg.speed[0]) * drift
    s = np.concatenate([[0.0], np.cumsum(v)])
    s = s[s <= path_s[-1]]
    n = len(s)
    base = np.stack([np.interp(s, path_s, path[:, 0]), np.interp(s, path_s, path[:, 1])], axis=1)
    nrm = np.stack([np.interp(s, path_s, normal[:, 0]), np.interp(s, path_s, normal[:, 1])], axis=1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    wander = cfg.lane_wander * _smooth_noise(rng, n, 30.0 / mean_v)
    xy = base + nrm * wander[:, None]
    heading = np.arctan2(np.interp(s, path_s, tan[:, 1]), np.interp(s, path_s, tan[:, 0]))
    yaw = heading + np.radians(cfg.yaw_noise_deg) * _smooth_noise(rng, n, 3.0)
    yaw = np.angle(np.exp(1j * yaw))
    leg = leg_dense[np.clip(np.searchsorted(path_s, s), 0, len(leg_dense) - 1)]
    return Trajectory(xy, yaw, leg, s, path, path_s, tuple(kinds), cfg.frame_dt)


def revisits(xy: np.ndarray, yaw: np.ndarray, s: np.ndarray, radius: float,
             exclude_m: float) -> tuple[np.ndarray, np.ndarray]:
    """For each frame, the nearest earlier frame within ``radius`` metres, driven at least ``exclude_m``
    metres before it (``s`` is the driven distance of each frame).

    Returns:
        (revisit_of (N,) int, -1 if none; reverse (N,) bool, True if the headings differ by > 90 deg).
    """
    n = len(xy)
    of = np.full(n, -1, dtype=np.int64)
    rev = np.zeros(n, dtype=bool)
    for i in range(n):
        m = int(np.searchsorted(s, s[i] - exclude_m, side="right"))
        if m == 0:
            continue
        d = np.linalg.norm(xy[:m] - xy[i], axis=1)
        j = int(np.argmin(d))
        if d[j] <= radius:
            of[i] = j
            rev[i] = math.cos(yaw[i] - yaw[j]) < 0
    return of, rev
