"""``cctnet replay``: drive a running service with a recording's scans in loop-closure mode.

Every ``every``-th PointCloud2 of the scan topic goes to ``POST /v1/maps/{map}/localize?add=true`` (query,
then add), with the pose matched by time from the pose topic when one is given and carried onto the scans'
frame by ``/tf_static`` (service/ros/bags.py ``sensor_track``; identity without a pose topic, and then no
trajectory is known), the bag's name as session and the scan's stamp as time, excluding the
session's last ``exclude_recent_s`` seconds (the robot's immediate past is no loop closure). The hits the
service accepted as loop closures (``Hit.accepted``: verified by registration) are the result, written as
a CSV, a g2o pose graph (service/pose_graph.py) and a plot (service/closure_plot.py). docs/replay.md.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from service.client import BadRequest, Client
from service.config import ReplaySettings
from service.pose_graph import Closure, Edge, Vertex, closures_csv, g2o_text, relative_edge, vertex_of
from service.ros.bags import read_scans, scan_count, sensor_track
from service.ros.poses import TfFilter

EMPTY_SCAN_CODE = "empty_scan"  # the service's 422 for a scan with no point in the sensor's view
CSV_NAME = "closures.csv"
G2O_NAME = "closures.g2o"
PLOT_NAME = "closures.png"


@dataclass(frozen=True)
class ReplayOptions:
    bag: Path
    topic: str
    map_name: str
    odom_topic: str | None = None
    every: int = 1
    session_id: str | None = None  # the bag's file name when None
    robot_id: str = ""
    tf: TfFilter = field(default_factory=TfFilter)


@dataclass(frozen=True)
class SentScan:
    keyframe_id: int
    scan_index: int
    stamp: float
    pose: np.ndarray | None  # world pose from the pose topic; None without one


@dataclass
class ReplayResult:
    scans: list[SentScan] = field(default_factory=list)
    closures: list[Closure] = field(default_factory=list)
    keyframe_poses: dict[int, np.ndarray] = field(default_factory=dict)  # every keyframe seen, by id
    skipped_no_pose: int = 0
    skipped_empty: int = 0  # no finite point, or none in the map's sensor view (the service's empty_scan)
    pose_note: str = "no pose topic: no trajectory"
    hits: int = 0
    seconds: float = 0.0

    @property
    def poses_known(self) -> bool:
        return bool(self.scans) and all(s.pose is not None for s in self.scans)


def replay(client: Client, options: ReplayOptions, settings: ReplaySettings | None = None,
           progress: bool = True) -> ReplayResult:
    """Send the bag's scans through ``localize`` with add; the accepted hits are the loop closures."""
    from tqdm import tqdm

    settings = settings or ReplaySettings()
    session = options.session_id if options.session_id is not None else options.bag.name
    track = None
    result = ReplayResult()
    if options.odom_topic:
        track, result.pose_note = sensor_track(options.bag, options.topic, options.odom_topic, options.tf)
    total = math.ceil(scan_count(options.bag, options.topic) / options.every)
    start = time.perf_counter()
    bar = tqdm(total=total, unit="scan", desc=f"replay {options.bag.name}", disable=not progress)
    try:
        for scan in read_scans(options.bag, options.topic, options.every):
            bar.update(1)
            pose = None
            if track is not None:
                pose = track.at(scan.stamp, settings.pose_tolerance_s)
                if pose is None:
                    result.skipped_no_pose += 1
                    continue
            if not len(scan.points):
                result.skipped_empty += 1
                continue
            try:
                res = client.localize(
                    options.map_name, pose if pose is not None else np.eye(4), scan.points, k=settings.k,
                    add=True, timestamp=scan.stamp, robot_id=options.robot_id, session_id=session,
                    filters={"exclude_session_within_s": settings.exclude_recent_s},
                    metadata={"bag": options.bag.name, "scan_index": scan.index})
            except BadRequest as exc:
                if exc.code != EMPTY_SCAN_CODE:
                    raise
                result.skipped_empty += 1  # a blank sweep (start-up, a blocked sensor) ends no replay
                continue
            if res.keyframe is None:  # pragma: no cover - localize with add always returns the keyframe
                raise RuntimeError("localize with add=true returned no keyframe")
            kf = res.keyframe
            result.scans.append(SentScan(kf.id, scan.index, scan.stamp, pose))
            result.keyframe_poses[kf.id] = kf.pose.matrix
            result.hits += len(res.hits)
            for hit in res.hits:
                if not hit.accepted or hit.relative_pose is None:
                    continue
                result.keyframe_poses.setdefault(hit.keyframe_id, hit.pose.matrix)
                result.closures.append(Closure(
                    query_id=kf.id, query_stamp=scan.stamp, keyframe_id=hit.keyframe_id,
                    keyframe_stamp=hit.timestamp, similarity=hit.similarity,
                    overlap=float(hit.overlap_estimate or 0.0),
                    relative_matrix=np.asarray(hit.relative_pose["matrix"], dtype=np.float64),
                    information=np.asarray(hit.relative_pose["information"], dtype=np.float64)))
            bar.set_postfix(closures=len(result.closures), refresh=False)
    finally:
        bar.close()
    result.seconds = time.perf_counter() - start
    return result


def pose_graph(result: ReplayResult, settings: ReplaySettings) -> tuple[list[Vertex], list[Edge]]:
    """Vertices (when the poses are known) and edges: odometry between consecutive scans (when the poses are
    known), then one per loop closure."""
    closure_edges = [c.edge(settings.information_scale) for c in result.closures]
    if not result.poses_known:
        return [], closure_edges
    vertices = [vertex_of(i, m) for i, m in sorted(result.keyframe_poses.items())]
    odo_info = np.diag([settings.odometry_information_xy, settings.odometry_information_xy,
                        settings.odometry_information_theta])
    odometry = [relative_edge(a.keyframe_id, b.keyframe_id, a.pose, b.pose, odo_info)
                for a, b in zip(result.scans, result.scans[1:], strict=False)
                if a.pose is not None and b.pose is not None]
    return vertices, odometry + closure_edges


def write_outputs(result: ReplayResult, out_dir: Path, settings: ReplaySettings | None = None,
                  title: str = "") -> dict[str, Path]:
    """closures.csv, closures.g2o and closures.png in ``out_dir``; returns their paths by kind."""
    from service.closure_plot import plot_closures

    settings = settings or ReplaySettings()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out_dir / CSV_NAME, "g2o": out_dir / G2O_NAME, "plot": out_dir / PLOT_NAME}
    paths["csv"].write_text(closures_csv(result.closures))
    paths["g2o"].write_text(g2o_text(*pose_graph(result, settings)))
    stamps = {s.keyframe_id: s.stamp for s in result.scans}
    trajectory = ([result.keyframe_poses[s.keyframe_id][:2, 3] for s in result.scans]
                  if result.poses_known else None)
    plot_closures(result.closures, paths["plot"], title=title, trajectory=trajectory,
                  keyframe_xy={i: m[:2, 3] for i, m in result.keyframe_poses.items()},
                  stamps=stamps)
    return paths
