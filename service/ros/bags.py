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
from service.ros.poses import POSE_TYPES, PoseTrack, TfFilter, poses_of, stamp_seconds

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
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
    with open_bag(path) as reader:
        conns = _connections(reader, topic, POSE_TYPES)
        for conn, bag_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for stamp, matrix in poses_of(conn.msgtype, msg, tf):
                stamps.append(stamp if stamp > 0 else bag_ns * NANOSECONDS)
                matrices.append(matrix)
    if not stamps:
        which = f" with child frame {tf.child!r}" if tf.child else ""
        raise BagError(f"topic {topic!r} holds no pose{which}")
    return PoseTrack(stamps, matrices)
