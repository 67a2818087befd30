"""Loop closures as a pose graph: g2o ``VERTEX_SE2`` / ``EDGE_SE2`` text and a CSV of the closures.

Pure formatting (numpy only), so that ``cctnet replay`` and the server can write the same files.

g2o's 2-D SLAM format, one element per line (docs/replay.md)::

    VERTEX_SE2 id x y theta
    EDGE_SE2 from to dx dy dtheta i11 i12 i13 i22 i23 i33

``dx dy dtheta`` is the pose of ``to`` in the frame of ``from`` (for a loop closure the hit's
``relative_pose``, keyframe_T_query, so ``from`` is the keyframe and ``to`` the query) and ``i..`` the upper
triangle of its 3x3 information matrix in the order (x, y, theta).

The planar information of a loop closure comes from the hit's 6x6 information (order tx, ty, tz, rx, ry,
rz) by marginalising z, roll and pitch out: the Schur complement ``A - B D^+ B^T`` of the (tx, ty, rz)
block ``A`` (``D`` the (tz, rx, ry) block, ``^+`` the pseudo-inverse). That is the information of the
planar pose when the other three are unknown, not merely the sub-block (which would claim that they are
known exactly). The registration's Hessian treats every correspondence as independent and so is
over-confident; ``scale`` multiplies it (``CCTNET_REPLAY_INFORMATION_SCALE``).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

PLANAR = (0, 1, 5)  # tx, ty, rz in the 6x6 order tx, ty, tz, rx, ry, rz
OUT_OF_PLANE = (2, 3, 4)
UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
FLOAT_FORMAT = "{:.9g}"


@dataclass(frozen=True)
class Vertex:
    id: int
    x: float
    y: float
    theta: float


@dataclass(frozen=True)
class Edge:
    source: int
    target: int
    dx: float
    dy: float
    dtheta: float
    information: np.ndarray  # (3, 3), order x, y, theta


@dataclass(frozen=True)
class Closure:
    """One accepted loop closure: the query's keyframe matched an earlier keyframe."""

    query_id: int
    query_stamp: float
    keyframe_id: int
    keyframe_stamp: float
    similarity: float
    overlap: float
    relative_matrix: np.ndarray  # (4, 4) keyframe_T_query
    information: np.ndarray  # (6, 6) order tx, ty, tz, rx, ry, rz

    def edge(self, scale: float = 1.0) -> Edge:
        dx, dy, dtheta = se2_of(self.relative_matrix)
        info = planar_information(self.information, scale)
        return Edge(self.keyframe_id, self.query_id, dx, dy, dtheta, info)


def se2_of(matrix: np.ndarray) -> tuple[float, float, float]:
    """x, y and heading (radians, in (-pi, pi]) of a 4x4 transform."""
    m = np.asarray(matrix, dtype=np.float64).reshape(4, 4)
    return float(m[0, 3]), float(m[1, 3]), math.atan2(m[1, 0], m[0, 0])


def vertex_of(vertex_id: int, matrix: np.ndarray) -> Vertex:
    return Vertex(vertex_id, *se2_of(matrix))


def relative_edge(source: int, target: int, world_source: np.ndarray, world_target: np.ndarray,
                  information: np.ndarray) -> Edge:
    """The edge from ``source`` to ``target`` that two world poses imply (an odometry edge)."""
    rel = np.linalg.inv(np.asarray(world_source, np.float64)) @ np.asarray(world_target, np.float64)
    return Edge(source, target, *se2_of(rel), np.asarray(information, dtype=np.float64))


def planar_information(information: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """The (x, y, theta) information of a 6x6 (tx, ty, tz, rx, ry, rz) one, the rest marginalised out."""
    info = np.asarray(information, dtype=np.float64).reshape(6, 6)
    info = (info + info.T) / 2
    a = info[np.ix_(PLANAR, PLANAR)]
    b = info[np.ix_(PLANAR, OUT_OF_PLANE)]
    d = info[np.ix_(OUT_OF_PLANE, OUT_OF_PLANE)]
    marginal = a - b @ np.linalg.pinv(d) @ b.T
    return scale * (marginal + marginal.T) / 2


def _num(v: float) -> str:
    return FLOAT_FORMAT.format(float(v))


def g2o_text(vertices: Iterable[Vertex], edges: Iterable[Edge]) -> str:
    lines = [f"VERTEX_SE2 {v.id} {_num(v.x)} {_num(v.y)} {_num(v.theta)}" for v in vertices]
    for e in edges:
        info = " ".join(_num(e.information[i, j]) for i, j in UPPER)
        lines.append(f"EDGE_SE2 {e.source} {e.target} {_num(e.dx)} {_num(e.dy)} {_num(e.dtheta)} {info}")
    return "\n".join(lines) + "\n" if lines else ""


def parse_g2o(text: str) -> tuple[list[Vertex], list[Edge]]:
    """The VERTEX_SE2 and EDGE_SE2 lines of a g2o file (other lines are ignored)."""
    vertices, edges = [], []
    for line in text.splitlines():
        parts = line.split()
        if parts and parts[0] == "VERTEX_SE2":
            vertices.append(Vertex(int(parts[1]), *map(float, parts[2:5])))
        elif parts and parts[0] == "EDGE_SE2":
            vals = list(map(float, parts[3:12]))
            info = np.zeros((3, 3))
            for (i, j), v in zip(UPPER, vals[3:], strict=True):
                info[i, j] = info[j, i] = v
            edges.append(Edge(int(parts[1]), int(parts[2]), *vals[:3], info))
    return vertices, edges


CSV_COLUMNS = ("query_id", "query_stamp", "keyframe_id", "keyframe_stamp", "similarity", "overlap",
               "dx", "dy", "dz", "dyaw_deg", "qx", "qy", "qz", "qw")


def closures_csv(closures: Iterable[Closure]) -> str:
    """One row per closure, :data:`CSV_COLUMNS`: the relative pose keyframe_T_query as translation, yaw and
    quaternion (x, y, z, w)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for c in closures:
        m = np.asarray(c.relative_matrix, dtype=np.float64)
        q = quaternion_of(m[:3, :3])
        writer.writerow([c.query_id, _num(c.query_stamp), c.keyframe_id, _num(c.keyframe_stamp),
                         _num(c.similarity), _num(c.overlap), *(_num(v) for v in m[:3, 3]),
                         _num(math.degrees(se2_of(m)[2])), *(_num(v) for v in q)])
    return buf.getvalue()


def quaternion_of(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix, w >= 0."""
    r = np.asarray(rotation, dtype=np.float64)
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return x, y, z, w
