"""Build a world along an external trajectory (KITTI ``poses.txt`` + ``calib.txt``) and scan it there.

The driven path, shifted from the right-hand lane to the road's centreline, becomes the road network:
it is cut into pieces, and the pieces that drive over a road already laid (a revisit) are dropped, so a
street driven twice gets one frontage. The ground follows the trajectory's hills: the plane fitted to the
points one mount height below the sensor (along each pose's own z axis), plus a smooth raster of what that
plane misses, interpolated from the nearest of those points, so that the sensor stays at its mount height
above the ground on a hilly route. Poses are used as given (6-DoF); visits (for the parked cars) change
each time the trajectory comes back to a place it has seen.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sim.movables import Movables
from sim.plan import SequencePlan
from sim.presets import REVISIT_EXCLUDE_M, REVISIT_RADIUS, SequenceConfig
from sim.trajectory import Trajectory, revisits
from sim.world import ROAD_SAMPLE_STEP, RoadGraph, Town, _resample, polyline_frames, populate

# Pieces of the path (metres) tested one at a time for overlap with the roads laid before.
PIECE_LENGTH: float = 20.0
# Shortest stretch of new road worth a frontage, metres.
MIN_ROAD_LENGTH: float = 15.0
# Terrain raster: node spacing and margin beyond the path (metres); each node's height comes from a local
# plane through its nearest ground points, weighted by inverse squared distance (+ TERRAIN_SOFTENING m^2),
# with a small ridge penalty on the slopes so that a line of points (a path) gives no sideways slope.
TERRAIN_CELL: float = 2.0
TERRAIN_MARGIN: float = 120.0
TERRAIN_NEIGHBOURS: int = 12
TERRAIN_SOFTENING: float = 1.0
TERRAIN_RIDGE: float = 0.1


def _euler_zyx(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(yaw, pitch, roll) with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r = poses[:, :3, :3]
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    pitch = -np.arcsin(np.clip(r[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    return yaw, pitch, roll


def road_graph_along(xy: np.ndarray, lane_offset: float,
                     road_half_width: float) -> tuple[RoadGraph, np.ndarray]:
    """Road links following a driven path; returns the graph and every centreline sample (for clearance)."""
    from scipy.spatial import cKDTree

    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-3])
    path = _resample(xy[keep], ROAD_SAMPLE_STEP)
    _, _, normal = polyline_frames(path)
    centre = path + normal * lane_offset
    piece = max(int(PIECE_LENGTH / ROAD_SAMPLE_STEP), 2)
    laid: list[np.ndarray] = []
    runs: list[list[np.ndarray]] = [[]]
    for lo in range(0, len(centre), piece):
        chunk = centre[lo:lo + piece + 1]
        if laid:
            dist, _ = cKDTree(np.concatenate(laid)).query(chunk)
            repeated = np.mean(dist < road_half_width) > 0.5
        else:
            repeated = False
        if repeated:
            runs.append([])
        else:
            runs[-1].append(chunk)
            laid.append(chunk)
    polylines, nodes, edges = [], [], []
    for run in runs:
        if not run:
            continue
        poly = _resample(np.concatenate(run), ROAD_SAMPLE_STEP)
        if len(poly) * ROAD_SAMPLE_STEP < MIN_ROAD_LENGTH:
            continue
        nodes += [poly[0], poly[-1]]
        edges.append((len(nodes) - 2, len(nodes) - 1))
        polylines.append(poly)
    if not polylines:
        raise ValueError("the trajectory is too short to lay a road along it")
    return RoadGraph(np.array(nodes), edges, polylines), centre


def terrain_from_poses(poses: np.ndarray, mount_height: float
                       ) -> tuple[tuple[float, float, float], tuple[np.ndarray, tuple[float, float], float]]:
    """Ground under a trajectory: the points ``mount_height`` below each sensor along its own z axis, as a
    fitted plane ``(g0, gx, gy)`` plus a raster ``(height_map, origin, cell)`` of the residual heights."""
    from scipy.spatial import cKDTree

    below = poses[:, :3, 3] - mount_height * poses[:, :3, 2]
    design = np.c_[np.ones(len(below)), below[:, :2]]
    g0, gx, gy = np.linalg.lstsq(design, below[:, 2], rcond=None)[0]
    residual = below[:, 2] - design @ np.array([g0, gx, gy])
    lo = below[:, :2].min(axis=0) - TERRAIN_MARGIN
    hi = below[:, :2].max(axis=0) + TERRAIN_MARGIN
    nx, ny = (np.ceil((hi - lo) / TERRAIN_CELL).astype(int) + 1).tolist()
    gxs, gys = np.meshgrid(lo[0] + TERRAIN_CELL * np.arange(nx), lo[1] + TERRAIN_CELL * np.arange(ny))
    k = min(TERRAIN_NEIGHBOURS, len(below))
    nodes = np.c_[gxs.ravel(), gys.ravel()]
    dist, idx = cKDTree(below[:, :2]).query(nodes, k=k)
    dist, idx = dist.reshape(len(dist), -1), idx.reshape(len(idx), -1)
    w = 1.0 / (np.square(dist) + TERRAIN_SOFTENING)
    # Weighted least squares of h = c + bx dx + by dy around each node (dx, dy: neighbour - node).
    d = below[idx, :2] - nodes[:, None, :]
    design = np.concatenate([np.ones(idx.shape + (1,)), d], axis=2)
    normal = np.einsum("nk,nki,nkj->nij", w, design, design) + np.diag([0.0, TERRAIN_RIDGE, TERRAIN_RIDGE])
    rhs = np.einsum("nk,nki,nk->ni", w, design, residual[idx])
    heights = np.linalg.solve(normal, rhs[..., None])[:, 0, 0]
    plane = (float(g0), float(gx), float(gy))
    return plane, (heights.reshape(ny, nx), (float(lo[0]), float(lo[1])), TERRAIN_CELL)


def plan_external(lidar_poses: np.ndarray, cfg: SequenceConfig, seed: int,
                  frame_dt: float = 0.1) -> SequencePlan:
    """A ``SequencePlan`` whose town is built along ``lidar_poses`` (N, 4, 4), one frame per pose."""
    poses = np.asarray(lidar_poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) < 2:
        raise ValueError(f"need (N >= 2, 4, 4) poses, got {poses.shape}")
    xy, z = poses[:, :2, 3], poses[:, 2, 3]
    yaw, pitch, roll = _euler_zyx(poses)
    tc = cfg.town
    graph, centre = road_graph_along(xy, cfg.route.lane_offset, tc.road_half_width)
    plane, height = terrain_from_poses(poses, cfg.sensor.mount_height)
    rng = np.random.default_rng([seed, cfg.town_seed, 17])
    town: Town = populate(tc, seed, rng, graph, plane, road_points=centre, height=height)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    of, _ = revisits(xy, yaw, s, REVISIT_RADIUS, REVISIT_EXCLUDE_M)
    is_revisit = of >= 0
    visit = np.concatenate([[0], np.cumsum(is_revisit[1:] != is_revisit[:-1])])
    kinds = tuple("revisit" if is_revisit[np.argmax(visit == v)] else "new"
                  for v in range(int(visit.max()) + 1))
    traj = Trajectory(xy, yaw, visit, s, xy, s, kinds, frame_dt)
    run_seed = 7919 * seed + cfg.seed_offset
    return SequencePlan(cfg, seed, town, traj, z, pitch, roll, Movables(town, traj, cfg.movables, run_seed))


def plan_from_kitti(sequence_dir: Path | str, cfg: SequenceConfig, seed: int) -> SequencePlan:
    """``plan_external`` on the ``poses.txt`` (+ ``calib.txt``, ``times.txt``) of a KITTI sequence dir."""
    from model.datasets import read_kitti_poses

    root = Path(sequence_dir)
    calib = root / "calib.txt"
    poses = read_kitti_poses(root / "poses.txt", calib if calib.is_file() else None)
    times = root / "times.txt"
    dt = cfg.route.frame_dt
    if times.is_file():
        t = np.array([float(v) for v in times.read_text().split()])
        if len(t) > 1:
            dt = float(np.median(np.diff(t)))
    return plan_external(poses, cfg, seed, dt)
