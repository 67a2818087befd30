"""PointCloud2 decoding (model/pointcloud2.py), its ROS 2 CDR bytes (model/ros2_cdr.py, byte-exact against
rosbags' serialiser), bags written by rosbags' own writers (ROS 1, ROS 2 sqlite3 and mcap) read back by
service/ros/, and the pose-graph formatting (service/pose_graph.py)."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from model.format_error import FormatError
from model.formats import read_scan
from model.pointcloud2 import FLOAT32, UINT16, PointCloud2, PointField, cloud_points, make_cloud
from model.ros2_cdr import parse_pointcloud2, serialize_pointcloud2
from service.pose_graph import (
    Closure,
    closures_csv,
    g2o_text,
    parse_g2o,
    planar_information,
    quaternion_of,
    vertex_of,
)
from service.ros.bag_writer import BAG_KINDS, cloud_msg, typestore, write_bag
from service.ros.bags import BagError, read_poses, read_scans, scan_count, sensor_track
from service.ros.poses import PoseTrack, StaticTree, TfFilter

POSE_TYPES = {"nav_msgs/msg/Odometry": "/odom", "geometry_msgs/msg/PoseStamped": "/pose",
              "tf2_msgs/msg/TFMessage": "/tf"}


def _points(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0, 10, (n, 4)).astype(np.float32)


def _pose(x: float, y: float, yaw_deg: float) -> np.ndarray:
    a = math.radians(yaw_deg)
    m = np.eye(4)
    m[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    m[:2, 3] = x, y
    return m


# ------------------------------------------------------------------------------------------ layouts
@pytest.mark.parametrize("dtype", ["f4", "f8"])
@pytest.mark.parametrize("bigendian", [False, True])
@pytest.mark.parametrize("height,pad,row_pad,xyz_offset", [(1, 0, 0, 0), (4, 3, 5, 8), (6, 12, 0, 4)])
def test_any_layout_decodes_exactly(dtype, bigendian, height, pad, row_pad, xyz_offset):
    pts = _points(24)
    cloud = make_cloud(pts, dtype=dtype, bigendian=bigendian, height=height, pad=pad, row_pad=row_pad,
                       xyz_offset=xyz_offset)
    assert np.array_equal(cloud_points(cloud), pts)
    # the CDR bytes carry it unchanged, in either byte order of the message itself
    for little in (True, False):
        assert np.array_equal(cloud_points(parse_pointcloud2(serialize_pointcloud2(cloud, little))), pts)


def test_driver_layout_with_shuffled_fields_and_a_ring_channel():
    """An Ouster-like record: intensity before x, a uint16 ring between, 32-byte points."""
    pts = _points(10)
    rec = np.dtype({"names": ["reflectivity", "ring", "x", "y", "z"],
                    "formats": [">f4", ">u2", ">f4", ">f4", ">f4"], "offsets": [0, 4, 8, 12, 16],
                    "itemsize": 32})
    records = np.zeros(10, rec)
    records["x"], records["y"], records["z"], records["reflectivity"] = pts.T
    records["ring"] = np.arange(10)
    fields = (PointField("reflectivity", 0, FLOAT32), PointField("ring", 4, UINT16),
              PointField("x", 8, FLOAT32), PointField("y", 12, FLOAT32), PointField("z", 16, FLOAT32))
    cloud = PointCloud2(height=1, width=10, fields=fields, is_bigendian=True, point_step=32, row_step=320,
                        data=records.tobytes())
    assert np.array_equal(cloud_points(cloud), pts)
    no_intensity = replace(cloud, fields=fields[1:])
    assert np.array_equal(cloud_points(no_intensity)[:, :3], pts[:, :3])
    assert not cloud_points(no_intensity)[:, 3].any()


def test_organised_cloud_drops_nan_and_inf_points():
    pts = _points(8 * 16)
    pts[::3, 0] = np.nan  # missing returns of an organised driver
    pts[1::7, 2] = np.inf
    pts[5, 3] = np.nan  # a point with a bad intensity stays, intensity 0
    keep = np.isfinite(pts[:, :3]).all(axis=1)
    got = cloud_points(make_cloud(pts, height=8, bigendian=True, dtype="f8"))
    want = pts[keep].copy()
    want[~np.isfinite(want[:, 3]), 3] = 0.0
    assert np.array_equal(got, want) and len(got) == keep.sum() < len(pts)


def test_float64_beyond_float32_is_dropped_not_kept_as_inf():
    pts = np.array([[1e300, 0, 0, 0], [1, 2, 3, 4]], dtype=np.float64)
    assert np.array_equal(cloud_points(make_cloud(pts, dtype="f8")), [[1, 2, 3, 4]])


def test_read_scan_knows_the_format():
    pts = _points(30)
    scan = read_scan(serialize_pointcloud2(make_cloud(pts, height=3)), "ros2_pointcloud2")
    assert np.array_equal(scan.points, pts)


@pytest.mark.parametrize("little", [True, False])
def test_cdr_is_byte_exact_with_rosbags(little):
    ts = typestore("sqlite3")
    cloud = replace(make_cloud(_points(12), dtype="f8", bigendian=not little, height=3, pad=3, row_pad=5),
                    stamp=1234.25, frame_id="os_lidar")
    msg = cloud_msg(ts, cloud, cloud.stamp, "sqlite3")
    theirs = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2", little_endian=little))
    assert serialize_pointcloud2(cloud, little) == theirs
    back = parse_pointcloud2(theirs)
    assert back == replace(cloud, is_dense=False)


@pytest.mark.parametrize("mutate,words", [
    (lambda b: b[:3], "too short"),
    (lambda b: b"\x00\x07" + b[2:], "not plain CDR"),
    (lambda b: b[:-30], "ends inside data"),
])
def test_malformed_cdr_names_the_problem(mutate, words):
    raw = serialize_pointcloud2(make_cloud(_points(5)))
    with pytest.raises(FormatError) as err:
        parse_pointcloud2(mutate(raw))
    assert err.value.code == "bad_pointcloud2" and words in err.value.detail


@pytest.mark.parametrize("change,words", [
    ({"row_step": 10}, "row_step"),
    ({"point_step": 8}, "does not fit in point_step"),
    ({"height": 3}, "data has"),
    ({"fields": (PointField("x", 0, FLOAT32, 2), PointField("y", 4, FLOAT32), PointField("z", 8, FLOAT32))},
     "count 2"),
])
def test_impossible_layouts_are_refused(change, words):
    cloud = make_cloud(_points(5))
    with pytest.raises(FormatError) as err:
        cloud_points(replace(cloud, **change))
    assert err.value.code == "bad_pointcloud2" and words in err.value.detail


def test_point_limit_is_checked_before_decoding():
    with pytest.raises(FormatError) as err:
        cloud_points(make_cloud(_points(50)), max_points=49)
    assert err.value.code == "too_many_points"


# ------------------------------------------------------------------------------------------ bags
@pytest.mark.parametrize("kind", BAG_KINDS)
@pytest.mark.parametrize("pose_type", list(POSE_TYPES))
def test_bag_scans_and_poses_read_back_exactly(tmp_path: Path, kind, pose_type):
    pts = [_points(40 + i, seed=i) for i in range(5)]
    pts[2][::4, 1] = np.nan
    clouds = [make_cloud(p, bigendian=i % 2 == 1, dtype="f8" if i == 3 else "f4", height=2 if i == 2 else 1)
              for i, p in enumerate(pts)]
    stamps = [50.0 + 0.1 * i for i in range(5)]
    poses = [_pose(3.0 * i, -1.0 * i, 20.0 * i) for i in range(5)]
    topic = POSE_TYPES[pose_type]
    bag = write_bag(tmp_path / "rec", kind, clouds, stamps, poses, pose_type=pose_type, pose_topic=topic,
                    pose_offset_s=0.02)
    assert scan_count(bag, "/points") == 5
    scans = list(read_scans(bag, "/points"))
    assert [s.index for s in scans] == list(range(5)) and {s.frame_id for s in scans} == {"velodyne"}
    assert [s.stamp for s in scans] == pytest.approx(stamps, abs=1e-9)
    for scan, p in zip(scans, pts, strict=True):
        assert np.array_equal(scan.points, p[np.isfinite(p).all(axis=1)])
    assert [s.index for s in read_scans(bag, "/points", every=2)] == [0, 2, 4]

    track = read_poses(bag, topic, TfFilter(child="velodyne"))
    assert len(track) == 5
    for t, want in zip(stamps, poses, strict=True):
        got = track.at(t, tolerance_s=0.05)
        assert got is not None and np.allclose(got, want, atol=1e-9)
        assert track.at(t, tolerance_s=0.01) is None  # 20 ms away: outside a 10 ms tolerance


def test_a_bare_mcap_file_reads_like_its_bag(tmp_path: Path):
    pts = _points(30)
    bag = write_bag(tmp_path / "rec", "mcap", [make_cloud(pts)], [2.0], [np.eye(4)])
    (scan,) = read_scans(next(bag.glob("*.mcap")), "/points")
    assert np.array_equal(scan.points, pts) and scan.stamp == 2.0


def test_bag_errors_name_the_topic(tmp_path: Path):
    bag = write_bag(tmp_path / "rec", "mcap", [make_cloud(_points(5))], [1.0], [np.eye(4)])
    with pytest.raises(BagError, match=r"no topic '/scan'.*/points \(sensor_msgs/msg/PointCloud2\)"):
        list(read_scans(bag, "/scan"))
    with pytest.raises(BagError, match="carries nav_msgs/msg/Odometry"):
        list(read_scans(bag, "/odom"))
    with pytest.raises(BagError, match="no pose with child frame 'base_link'"):
        tf_bag = write_bag(tmp_path / "tf", "sqlite3", [make_cloud(_points(5))], [1.0], [np.eye(4)],
                           pose_type="tf2_msgs/msg/TFMessage", pose_topic="/tf")
        read_poses(tf_bag, "/tf", TfFilter(child="base_link"))
    with pytest.raises(BagError, match="no bag at"):
        scan_count(tmp_path / "missing.bag", "/points")


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_odometry_of_the_base_is_carried_to_the_scans_frame_by_tf_static(tmp_path: Path, kind):
    base_T_mount, mount_T_lidar = _pose(0.8, 0.0, 0.0), _pose(0.1, -0.2, 90.0)
    base_T_mount[2, 3] = 1.2
    odom = [_pose(4.0 * i, 1.0, 10.0 * i) for i in range(4)]
    clouds = [make_cloud(_points(10, i)) for i in range(4)]
    stamps = [5.0 + 0.1 * i for i in range(4)]
    static = [("base_link", "mount", base_T_mount), ("mount", "velodyne", mount_T_lidar),
              ("base_link", "imu", _pose(9.0, 9.0, 9.0))]
    bag = write_bag(tmp_path / "ext", kind, clouds, stamps, odom, pose_frame="base_link", static=static)
    track, note = sensor_track(bag, "/points", "/odom")
    assert track.frame == "velodyne" and "carried to 'velodyne'" in note
    for t, base in zip(stamps, odom, strict=True):
        assert np.allclose(track.at(t, 1e-6), base @ base_T_mount @ mount_T_lidar, atol=1e-9)
    # without the chain the poses are used as they are, and the note says so
    bare = write_bag(tmp_path / "bare", kind, clouds, stamps, odom, pose_frame="base_link")
    track, note = sensor_track(bare, "/points", "/odom")
    assert track.frame == "base_link" and "no chain" in note
    assert np.allclose(track.at(stamps[1], 1e-6), odom[1])
    # /tf with the base as the child: the same chain applies
    tf_bag = write_bag(tmp_path / "tf", kind, clouds, stamps, odom, pose_frame="base_link", static=static,
                       pose_type="tf2_msgs/msg/TFMessage", pose_topic="/tf")
    track, _ = sensor_track(tf_bag, "/points", "/tf", TfFilter(child="base_link", parent="odom"))
    assert np.allclose(track.at(stamps[2], 1e-6), odom[2] @ base_T_mount @ mount_T_lidar, atol=1e-9)


def test_static_tree_composes_up_to_the_ancestor_only():
    tree = StaticTree()
    tree.add("a", "b", _pose(1, 0, 90))
    tree.add("/b", "c", _pose(0, 2, 0))
    assert np.allclose(tree.transform("a", "c"), _pose(1, 0, 90) @ _pose(0, 2, 0))
    assert np.allclose(tree.transform("b", "b"), np.eye(4))
    assert tree.transform("c", "a") is None and tree.transform("x", "c") is None
    tree.add("c", "a", np.eye(4))  # a cycle ends, it does not loop
    assert tree.transform("x", "c") is None


def test_pose_track_takes_the_nearest_stamp():
    track = PoseTrack([2.0, 1.0, 3.0], [_pose(2, 0, 0), _pose(1, 0, 0), _pose(3, 0, 0)])
    assert track.at(1.4, 0.5)[0, 3] == 1.0 and track.at(1.6, 0.5)[0, 3] == 2.0
    assert track.at(3.4, 0.5)[0, 3] == 3.0 and track.at(3.6, 0.5) is None and track.at(0.0, 0.5) is None


# ------------------------------------------------------------------------------------------ pose graph
def test_planar_information_marginalises_the_out_of_plane_part():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    info = a @ a.T + 6 * np.eye(6)
    covariance = np.linalg.inv(info)
    want = np.linalg.inv(covariance[np.ix_((0, 1, 5), (0, 1, 5))])
    assert np.allclose(planar_information(info), want)
    assert np.allclose(planar_information(info, scale=0.1), 0.1 * want)
    sub_block = info[np.ix_((0, 1, 5), (0, 1, 5))]
    assert not np.allclose(want, sub_block)  # the coupling matters: the sub-block would be over-confident


def test_g2o_and_csv_round_trip():
    rel = _pose(1.5, -0.25, 30.0)
    rel[2, 3] = 0.1
    info = np.diag([10.0, 20.0, 30.0, 40.0, 50.0, 60.0])
    closure = Closure(query_id=9, query_stamp=12.5, keyframe_id=2, keyframe_stamp=1.5, similarity=0.9,
                      overlap=0.6, relative_matrix=rel, information=info)
    vertices = [vertex_of(2, _pose(0, 0, 0)), vertex_of(9, _pose(5, 1, 45))]
    text = g2o_text(vertices, [closure.edge()])
    assert text.splitlines()[-1].split()[:3] == ["EDGE_SE2", "2", "9"]
    got_v, got_e = parse_g2o(text)
    assert [v.id for v in got_v] == [2, 9] and got_v[1].theta == pytest.approx(math.pi / 4)
    (edge,) = got_e
    assert (edge.dx, edge.dy, edge.dtheta) == pytest.approx((1.5, -0.25, math.radians(30)))
    assert np.allclose(edge.information, np.diag([10.0, 20.0, 60.0]))
    rows = closures_csv([closure]).splitlines()
    assert rows[0].startswith("query_id,query_stamp,keyframe_id")
    values = dict(zip(rows[0].split(","), rows[1].split(","), strict=True))
    assert float(values["dyaw_deg"]) == pytest.approx(30.0) and float(values["dz"]) == pytest.approx(0.1)
    q = [float(values[k]) for k in ("qx", "qy", "qz", "qw")]
    assert q == pytest.approx([0, 0, math.sin(math.radians(15)), math.cos(math.radians(15))])
    assert quaternion_of(np.eye(3)) == (0.0, 0.0, 0.0, 1.0)


def test_sim_bag_script_writes_a_readable_drive(tmp_path: Path, capsys):
    from scripts.sim_bag import main

    main(["--kind", "ros1", "--out", str(tmp_path / "drive"), "--speed", "40", "--columns", "60"])
    bag = tmp_path / "drive.bag"
    assert "scans on /points" in capsys.readouterr().out
    n = scan_count(bag, "/points")
    scans = list(read_scans(bag, "/points"))
    track = read_poses(bag, "/odom")
    assert n == len(scans) == len(track) > 4 and all(len(s.points) > 100 for s in scans)
    assert all(track.at(s.stamp, 1e-6) is not None for s in scans)
