"""Poses of a recording, matched to scans by time.

``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` / ``PoseWithCovarianceStamped`` and
``tf2_msgs/TFMessage`` (``/tf``) become one :class:`PoseTrack`: stamps and 4x4 parent-to-child transforms.
A scan takes the pose with the nearest stamp when it is within a tolerance
(``CCTNET_REPLAY_POSE_TOLERANCE_S``), none otherwise: a pose interpolated across a gap would be a guess
the pose graph then trusts.

From ``/tf`` only a direct transform is read: the one whose child is the scan's frame (or the frame
asked for), from any parent or the one asked for; a chain of transforms is not composed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

ODOMETRY_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped")
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = (*ODOMETRY_TYPES, POSE_STAMPED, TF_MESSAGE)
NANOSECONDS = 1e-9


def stamp_seconds(stamp: Any) -> float:
    """A ``builtin_interfaces/Time`` (ROS 1 times are read as the same type by rosbags) in seconds."""
    return int(stamp.sec) + int(stamp.nanosec) * NANOSECONDS


def pose_matrix(position: Any, orientation: Any) -> np.ndarray:
    """4x4 transform of a translation (x, y, z) and a quaternion (x, y, z, w), the quaternion normalised."""
    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)
    norm = np.linalg.norm(q)
    x, y, z, w = q / norm if norm > 0 else (0.0, 0.0, 0.0, 1.0)
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = [position.x, position.y, position.z]
    return m


@dataclass(frozen=True)
class TfFilter:
    """Which ``/tf`` transform is the pose: ``child`` (the scan's frame when None) from ``parent`` (any
    when None)."""

    child: str | None = None
    parent: str | None = None


def poses_of(msgtype: str, msg: Any, tf: TfFilter) -> list[tuple[float, np.ndarray]]:
    """(stamp, matrix) pairs a message holds: one for odometry and poses, the matching ones of a TFMessage."""
    if msgtype in ODOMETRY_TYPES:
        p = msg.pose.pose
        return [(stamp_seconds(msg.header.stamp), pose_matrix(p.position, p.orientation))]
    if msgtype == POSE_STAMPED:
        return [(stamp_seconds(msg.header.stamp), pose_matrix(msg.pose.position, msg.pose.orientation))]
    if msgtype == TF_MESSAGE:
        return [(stamp_seconds(t.header.stamp), pose_matrix(t.transform.translation, t.transform.rotation))
                for t in msg.transforms
                if t.child_frame_id.lstrip("/") == (tf.child or "").lstrip("/")
                and (tf.parent is None or t.header.frame_id.lstrip("/") == tf.parent.lstrip("/"))]
    raise ValueError(f"no poses in a {msgtype} message; pose topics are {', '.join(POSE_TYPES)}")


class PoseTrack:
    """Stamped poses, sorted by time; :meth:`at` gives the one nearest to a time."""

    def __init__(self, stamps: list[float], matrices: list[np.ndarray]) -> None:
        order = np.argsort(np.asarray(stamps, dtype=np.float64), kind="stable")
        self.stamps = np.asarray(stamps, dtype=np.float64)[order]
        self.matrices = np.asarray(matrices, dtype=np.float64).reshape(-1, 4, 4)[order]

    def __len__(self) -> int:
        return len(self.stamps)

    def at(self, t: float, tolerance_s: float) -> np.ndarray | None:
        """The pose stamped nearest to ``t`` when within ``tolerance_s`` seconds, else None."""
        if not len(self.stamps):
            return None
        i = int(np.searchsorted(self.stamps, t))
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        best = min(near, key=lambda j: abs(self.stamps[j] - t))
        return self.matrices[best].copy() if abs(self.stamps[best] - t) <= tolerance_s else None
