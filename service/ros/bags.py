"""Read scans and poses out of a ROS 1 bag (``.bag``) or a ROS 2 bag (a directory with ``metadata.yaml``
and sqlite3 or mcap storage) with ``rosbags``' ``AnyReader``.

Message definitions come from the bag where it carries them (ROS 1, mcap, newer sqlite3 bags), else from the
ROS 2 Humble type store. Stamps are the messages' header stamps (sensor time), the bag's receive time where
a header stamp is zero. Every problem with the recording raises :class:`BagError` naming the topic or file.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.format_error import FormatError
from model.pointcloud2 import PointCloud2, PointField, cloud_points
from service.ros.poses import (
    POSE_TYPES,
    TF_TYPES,
    PoseTrack,
    StaticTree,
    TfFilter,
    poses_of,
    stamp_seconds,
    transforms_of,
)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_STATIC = "/tf_static"
INSTALL_HINT = "reading bags needs rosbags: pip install 'cctnet-service[ros]'"
NANOSECONDS = 1e-9


class BagError(ValueError):
    """The recording cannot be read as asked (missing file or topic, wrong message type, bad message)."""


@dataclass(frozen=True)
class BagScan:
    index: int  # position among the topic's messages, from 0
    stamp: float  # seconds
    frame_id: str
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity; non-finite points dropped


@contextmanager
def open_bag(path: Path | str) -> Iterator[Any]:
    """An open ``rosbags.highlevel.AnyReader`` of one ROS 1 bag file or one ROS 2 bag directory."""
    try:
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise BagError(INSTALL_HINT) from exc
    path = Path(path)
    if not path.exists():
        raise BagError(f"no bag at {path}")
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            yield reader
    except AnyReaderError as exc:
        raise BagError(f"{path}: {exc}") from exc


def _connections(reader: Any, topic: str, types: tuple[str, ...]) -> list[Any]:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        known = ", ".join(sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections}))
        raise BagError(f"the bag has no topic {topic!r}; it has: {known or 'no topics'}")
    wrong = sorted({c.msgtype for c in conns if c.msgtype not in types})
    if wrong:
        raise BagError(f"topic {topic!r} carries {', '.join(wrong)}, not {' or '.join(types)}")
    return conns


def _stamp(msg: Any, bag_time_ns: int) -> float:
    stamp = stamp_seconds(msg.header.stamp)
    return stamp if stamp > 0 else bag_time_ns * NANOSECONDS


def to_cloud(msg: Any) -> PointCloud2:
    """A deserialised ``sensor_msgs/PointCloud2`` (rosbags' message class) as :class:`PointCloud2`."""
    return PointCloud2(height=int(msg.height), width=int(msg.width),
                       fields=tuple(PointField(f.name, int(f.offset), int(f.datatype), int(f.count))
                                    for f in msg.fields),
                       is_bigendian=bool(msg.is_bigendian), point_step=int(msg.point_step),
                       row_step=int(msg.row_step), data=np.asarray(msg.data, dtype=np.uint8).tobytes(),
                       is_dense=bool(msg.is_dense), stamp=stamp_seconds(msg.header.stamp),
                       frame_id=str(msg.header.frame_id))


def scan_count(path: Path | str, topic: str) -> int:
    """How many PointCloud2 messages ``topic`` holds (from the bag's index: nothing is read)."""
    with open_bag(path) as reader:
        return sum(c.msgcount for c in _connections(reader, topic, (POINTCLOUD2,)))


def read_scans(path: Path | str, topic: str, every: int = 1, max_points: int | None = None
               ) -> Iterator[BagScan]:
    """Every ``every``-th PointCloud2 of ``topic`` (the first, then every ``every``), decoded."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    with open_bag(path) as reader:
        conns = _connections(reader, topic, (POINTCLOUD2,))
        for index, (conn, bag_ns, raw) in enumerate(reader.messages(connections=conns)):
            if index % every:
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                points = cloud_points(to_cloud(msg), max_points)
            except FormatError as exc:
                raise BagError(f"{topic} message {index}: {exc.detail}") from exc
            yield BagScan(index, _stamp(msg, bag_ns), str(msg.header.frame_id), points)


def first_frame_id(path: Path | str, topic: str) -> str:
    """The header frame of the first PointCloud2 on ``topic`` ('' when the topic is empty)."""
    with open_bag(path) as reader:
        for conn, _, raw in reader.messages(connections=_connections(reader, topic, (POINTCLOUD2,))):
            return str(reader.deserialize(raw, conn.msgtype).header.frame_id)
    return ""


def read_poses(path: Path | str, topic: str, tf: TfFilter | None = None) -> PoseTrack:
    """Every pose on ``topic`` (Odometry, PoseStamped, PoseWithCovarianceStamped or TFMessage) as a track.

    For a TFMessage topic, ``tf`` picks the transform (its ``child`` is required)."""
    tf = tf or TfFilter()
    stamps: list[float] = []
    matrices: list[np.ndarray] = []
    frames: set[str | None] = set()
    with open_bag(path) as reader:
        conns = _connections(reader, topic, POSE_TYPES)
        for conn, bag_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for pose in poses_of(conn.msgtype, msg, tf):
                stamps.append(pose.stamp if pose.stamp > 0 else bag_ns * NANOSECONDS)
                matrices.append(pose.matrix)
                frames.add(pose.frame)
    if not stamps:
        which = f" with child frame {tf.child!r}" if tf.child else ""
        raise BagError(f"topic {topic!r} holds no pose{which}")
    if len(frames) > 1:
        raise BagError(f"topic {topic!r} holds poses of several frames: {', '.join(map(str, frames))}")
    return PoseTrack(stamps, matrices, frames.pop())


def read_static_tree(path: Path | str, topic: str = TF_STATIC) -> StaticTree:
    """The fixed transforms of ``topic`` (empty when the bag has no such topic)."""
    tree = StaticTree()
    with open_bag(path) as reader:
        conns = [c for c in reader.connections if c.topic == topic and c.msgtype in TF_TYPES]
        if conns:
            for conn, _, raw in reader.messages(connections=conns):
                for parent, child, _, matrix in transforms_of(reader.deserialize(raw, conn.msgtype)):
                    tree.add(parent, child, matrix)
    return tree


def sensor_track(path: Path | str, scan_topic: str, pose_topic: str, tf: TfFilter | None = None
                 ) -> tuple[PoseTrack, str]:
    """The poses of ``pose_topic`` as poses of the scans' frame, and a line saying how they were carried.

    A track of another frame (odometry of ``base_link``, scans in ``velodyne``) is carried onto the scans'
    frame by the ``/tf_static`` chain between the two; without one the poses are used as they are (said
    in the line)."""
    scan_frame = first_frame_id(path, scan_topic).lstrip("/")
    tf = tf or TfFilter()
    if tf.child is None:
        tf = TfFilter(child=scan_frame, parent=tf.parent)
    track = read_poses(path, pose_topic, tf)
    if track.frame is None or not scan_frame or track.frame == scan_frame:
        return track, f"poses of {track.frame or scan_frame or 'the scans'} used as the scans' poses"
    extrinsic = read_static_tree(path).transform(track.frame, scan_frame)
    if extrinsic is None:
        return track, (f"poses are of {track.frame!r}, scans of {scan_frame!r}, and {TF_STATIC} has no chain "
                       "between them: the poses are used as they are")
    note = f"poses of {track.frame!r} carried to {scan_frame!r} by {TF_STATIC}"
    return track.moved(extrinsic, scan_frame), note
