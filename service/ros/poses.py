"""Poses of a recording, matched to scans by time, and carried onto the scans' frame.

``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped`` / ``PoseWithCovarianceStamped`` and
``tf2_msgs/TFMessage`` (``/tf``) become one :class:`PoseTrack`: stamps and 4x4 parent-to-child transforms.
A scan takes the pose stamped nearest to it when within a tolerance (``CCTNET_REPLAY_POSE_TOLERANCE_S``),
none otherwise: a pose interpolated across a gap would be a guess the pose graph then trusts.

From ``/tf`` a direct transform is read: the one whose child is the asked frame (the scan's by default),
from any parent or the one asked for. Odometry is usually of the robot's base (``child_frame_id``
``base_link``) while the scans are in the sensor's frame: the fixed transforms of ``/tf_static``
(:class:`StaticTree`) carry it there, ``world_T_sensor = world_T_base @ base_T_sensor``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")  # ROS 2 and ROS 1 /tf, one layout
POSE_TYPES = (ODOMETRY, POSE_WITH_COVARIANCE, POSE_STAMPED, *TF_TYPES)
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


def _frame(name: str) -> str:
    return name.lstrip("/")  # ROS 1 frames may carry a leading slash


@dataclass(frozen=True)
class TfFilter:
    """Which ``/tf`` transform is the pose: ``child`` (the scan's frame when None) from ``parent`` (any
    when None)."""

    child: str | None = None
    parent: str | None = None


@dataclass(frozen=True)
class StampedPose:
    stamp: float
    matrix: np.ndarray
    frame: str | None  # the frame it is the pose of (child_frame_id); None where the message does not say


def transforms_of(msg: Any) -> list[tuple[str, str, float, np.ndarray]]:
    """(parent, child, stamp, parent_T_child) of every transform of a TFMessage."""
    return [(_frame(t.header.frame_id), _frame(t.child_frame_id), stamp_seconds(t.header.stamp),
             pose_matrix(t.transform.translation, t.transform.rotation)) for t in msg.transforms]


def poses_of(msgtype: str, msg: Any, tf: TfFilter) -> list[StampedPose]:
    """The poses a message holds: one for odometry and poses, the matching ones of a TFMessage."""
    if msgtype in (ODOMETRY, POSE_WITH_COVARIANCE):
        p = msg.pose.pose
        frame = _frame(msg.child_frame_id) if msgtype == ODOMETRY and msg.child_frame_id else None
        return [StampedPose(stamp_seconds(msg.header.stamp), pose_matrix(p.position, p.orientation), frame)]
    if msgtype == POSE_STAMPED:
        return [StampedPose(stamp_seconds(msg.header.stamp),
                            pose_matrix(msg.pose.position, msg.pose.orientation), None)]
    if msgtype in TF_TYPES:
        child = _frame(tf.child or "")
        return [StampedPose(stamp, matrix, c) for parent, c, stamp, matrix in transforms_of(msg)
                if c == child and (tf.parent is None or parent == _frame(tf.parent))]
    raise ValueError(f"no poses in a {msgtype} message; pose topics are {', '.join(POSE_TYPES)}")


class PoseTrack:
    """Stamped poses, sorted by time; :meth:`at` gives the one nearest to a time. ``frame``: the frame they
    are poses of, when the messages name it."""

    def __init__(self, stamps: list[float], matrices: list[np.ndarray], frame: str | None = None) -> None:
        order = np.argsort(np.asarray(stamps, dtype=np.float64), kind="stable")
        self.stamps = np.asarray(stamps, dtype=np.float64)[order]
        self.matrices = np.asarray(matrices, dtype=np.float64).reshape(-1, 4, 4)[order]
        self.frame = frame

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

    def moved(self, frame_T_target: np.ndarray, target: str) -> PoseTrack:
        """The same track as poses of ``target``, fixed at ``frame_T_target`` in this track's frame."""
        return PoseTrack(list(self.stamps), list(self.matrices @ frame_T_target), target)


class StaticTree:
    """The fixed transforms of ``/tf_static``: each frame's parent and parent_T_frame."""

    def __init__(self) -> None:
        self.parent_of: dict[str, tuple[str, np.ndarray]] = {}

    def add(self, parent: str, child: str, parent_T_child: np.ndarray) -> None:
        self.parent_of[_frame(child)] = (_frame(parent), np.asarray(parent_T_child, dtype=np.float64))

    def transform(self, ancestor: str, frame: str) -> np.ndarray | None:
        """ancestor_T_frame, composed up the tree from ``frame``; None when ``ancestor`` is not above it."""
        ancestor, frame = _frame(ancestor), _frame(frame)
        m = np.eye(4)
        for _ in range(len(self.parent_of) + 1):
            if frame == ancestor:
                return m
            if frame not in self.parent_of:
                return None
            frame, parent_T_frame = self.parent_of[frame]
            m = parent_T_frame @ m
        return None  # a cycle
