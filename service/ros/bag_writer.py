"""Write bags with rosbags' writers: ROS 1 (.bag), ROS 2 sqlite3 and ROS 2 mcap, holding PointCloud2 scans
and poses (nav_msgs/Odometry, geometry_msgs/PoseStamped or tf2_msgs/TFMessage). For the tests and for
``scripts/sim_bag.py`` (a simulated drive as a bag to try ``cctnet replay`` on)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from model.pointcloud2 import PointCloud2
from service.pose_graph import quaternion_of

BAG_KINDS = ("ros1", "sqlite3", "mcap")
SCAN_FRAME = "velodyne"
ODOM_FRAME = "odom"
NS = 1_000_000_000
# /tf messages also carry map -> odom, as a localiser publishes it; 1 km off, so that a reader taking it for
# the scan's pose shows
MAP_TO_ODOM_X_M = 1000.0


def typestore(kind: str) -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # rosbags' Noetic store lacks it; its definition is one line
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                       "tf2_msgs/msg/TFMessage"))
    return ts


def _time(ts: Any, t: float) -> Any:
    sec = int(math.floor(t))
    return ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * NS)) % NS)


def _header(ts: Any, t: float, frame: str, kind: str) -> Any:
    Header = ts.types["std_msgs/msg/Header"]
    if kind == "ros1":
        return Header(seq=0, stamp=_time(ts, t), frame_id=frame)
    return Header(stamp=_time(ts, t), frame_id=frame)


def cloud_msg(ts: Any, cloud: PointCloud2, t: float, kind: str) -> Any:
    PointField = ts.types["sensor_msgs/msg/PointField"]
    return ts.types["sensor_msgs/msg/PointCloud2"](
        header=_header(ts, t, cloud.frame_id or SCAN_FRAME, kind), height=cloud.height, width=cloud.width,
        fields=[PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                for f in cloud.fields],
        is_bigendian=cloud.is_bigendian, point_step=cloud.point_step, row_step=cloud.row_step,
        data=np.frombuffer(cloud.data, np.uint8).copy(), is_dense=cloud.is_dense)


def _geometry(ts: Any, matrix: np.ndarray) -> tuple[Any, Any]:
    m = np.asarray(matrix, dtype=np.float64)
    x, y, z, w = quaternion_of(m[:3, :3])
    return (ts.types["geometry_msgs/msg/Point"](x=m[0, 3], y=m[1, 3], z=m[2, 3]),
            ts.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))


def _transform(ts: Any, parent: str, child: str, matrix: np.ndarray, t: float, kind: str) -> Any:
    position, orientation = _geometry(ts, matrix)
    V3 = ts.types["geometry_msgs/msg/Vector3"]
    return ts.types["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, t, parent, kind), child_frame_id=child,
        transform=ts.types["geometry_msgs/msg/Transform"](
            translation=V3(x=position.x, y=position.y, z=position.z), rotation=orientation))


def pose_msg(ts: Any, msgtype: str, matrix: np.ndarray, t: float, kind: str, frame: str = SCAN_FRAME) -> Any:
    """A pose message of ``msgtype`` holding ``matrix`` as the pose of ``frame`` in the odometry frame."""
    position, orientation = _geometry(ts, matrix)
    Pose = ts.types["geometry_msgs/msg/Pose"]
    if msgtype == "nav_msgs/msg/Odometry":
        cov = np.zeros(36)
        return ts.types["nav_msgs/msg/Odometry"](
            header=_header(ts, t, ODOM_FRAME, kind), child_frame_id=frame,
            pose=ts.types["geometry_msgs/msg/PoseWithCovariance"](
                pose=Pose(position=position, orientation=orientation), covariance=cov),
            twist=ts.types["geometry_msgs/msg/TwistWithCovariance"](
                twist=ts.types["geometry_msgs/msg/Twist"](
                    linear=ts.types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    angular=ts.types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                covariance=cov))
    if msgtype == "geometry_msgs/msg/PoseStamped":
        return ts.types["geometry_msgs/msg/PoseStamped"](
            header=_header(ts, t, ODOM_FRAME, kind), pose=Pose(position=position, orientation=orientation))
    if msgtype == "tf2_msgs/msg/TFMessage":
        map_to_odom = np.eye(4)
        map_to_odom[0, 3] = MAP_TO_ODOM_X_M
        return ts.types["tf2_msgs/msg/TFMessage"](transforms=[
            _transform(ts, "map", ODOM_FRAME, map_to_odom, t, kind),
            _transform(ts, ODOM_FRAME, frame, matrix, t, kind)])
    raise ValueError(msgtype)


def write_bag(path: Path, kind: str, clouds: list[PointCloud2], stamps: list[float],
              poses: list[np.ndarray] | None = None, pose_type: str = "nav_msgs/msg/Odometry",
              scan_topic: str = "/points", pose_topic: str = "/odom", pose_offset_s: float = 0.0,
              pose_frame: str = SCAN_FRAME, static: Sequence[tuple[str, str, np.ndarray]] = ()) -> Path:
    """A bag of ``kind`` (ROS 1 file ``path`` with suffix .bag, or a ROS 2 directory ``path``); poses are
    of ``pose_frame``, stamped ``pose_offset_s`` after their scans; ``static`` (parent, child,
    parent_T_child) go on /tf_static first."""
    ts = typestore(kind)
    if kind == "ros1":
        from rosbags.rosbag1 import Writer as Writer1

        path = path.with_suffix(".bag")
        writer_ctx: Any = Writer1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer_ctx = Writer2(path, version=9, storage_plugin=plugin)
    serialize = ts.serialize_ros1 if kind == "ros1" else ts.serialize_cdr
    with writer_ctx as writer:
        scans = writer.add_connection(scan_topic, "sensor_msgs/msg/PointCloud2", typestore=ts)
        odom = writer.add_connection(pose_topic, pose_type, typestore=ts) if poses is not None else None
        if static:
            tf_type = "tf2_msgs/msg/TFMessage"
            conn = writer.add_connection("/tf_static", tf_type, typestore=ts)
            transforms = [_transform(ts, p, c, m, stamps[0], kind) for p, c, m in static]
            fixed = ts.types[tf_type](transforms=transforms)
            writer.write(conn, int(stamps[0] * NS), bytes(serialize(fixed, tf_type)))
        for i, (cloud, t) in enumerate(zip(clouds, stamps, strict=True)):
            if odom is not None and poses is not None:
                tp = t + pose_offset_s
                pose = pose_msg(ts, pose_type, poses[i], tp, kind, pose_frame)
                writer.write(odom, int(tp * NS), bytes(serialize(pose, pose_type)))
            msg = cloud_msg(ts, cloud, t, kind)
            writer.write(scans, int(t * NS), bytes(serialize(msg, "sensor_msgs/msg/PointCloud2")))
    return path
