"""``cctnet replay`` end to end: bags written by rosbags from simulated scans of two laps of a tiny town,
replayed through a real server on loopback; the CSV, g2o and PNG checked against the ground truth. Also
the ``application/x-ros2-pointcloud2`` content type on the keyframe and query routes."""

from __future__ import annotations

import json

import httpx
import numpy as np
import pytest
from typer.testing import CliRunner

from model.pointcloud2 import make_cloud
from model.ros2_cdr import serialize_pointcloud2
from scripts.sim_bag import drive as sim_drive
from service.cli import app
from service.client import Client
from service.pose_graph import parse_g2o
from service.process import ServiceProcess
from service.ros.bag_writer import write_bag
from tests.service_util import TINY_GEOMETRY, make_checkpoint, pose_at

pytestmark = pytest.mark.e2e

SPEED_M_PER_FRAME = 9.0  # two laps of the tiny town: 64 frames, the second lap within a metre of the first
COLUMNS = 180
FRAME_DT_S = 0.1
T0 = 1000.0
# The tiny random-weight test model's verified overlaps of true revisits are 0.35-0.65 at its 16x64
# images, under the production threshold (calibrated for the shipped model): accept at 0.35 here.
ACCEPT_MIN_OVERLAP = "0.35"
EXCLUDE_RECENT_S = "2.0"  # 20 frames, 180 m: a lap is 32 frames
MIN_CLOSURES = 5
REVISIT_M = 2.0
POSE_ERROR_M = 0.5
POSE_ERROR_DEG = 3.0
MEDIA = "application/x-ros2-pointcloud2"


@pytest.fixture(scope="module")
def drive():
    """Two laps of the simulator's tiny town: sensor-frame scans and world poses."""
    return sim_drive(SPEED_M_PER_FRAME, COLUMNS)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    env = {"CCTNET_ACCEPT_MIN_OVERLAP": ACCEPT_MIN_OVERLAP}
    with ServiceProcess(root / "data", make_checkpoint(root / "tiny.pt"), extra_env=env) as svc:
        yield svc


def _replay(args: list[str], monkeypatch=None) -> str:
    if monkeypatch is not None:  # the setting from the environment, else from the command line
        monkeypatch.setenv("CCTNET_REPLAY_EXCLUDE_RECENT_S", EXCLUDE_RECENT_S)
    result = CliRunner().invoke(app, ["replay", *args])
    assert result.exit_code == 0, result.output + repr(result.exception)
    return result.output


def test_replay_ros1_bag_with_odometry(tmp_path, drive, service, monkeypatch):
    scans, poses = drive
    # an organised, big-endian float64 cloud with NaN returns: what decoding must get right on the way
    clouds = []
    for p in scans:
        rows = 4
        padded = np.concatenate([p, np.full((-len(p) % rows, 4), np.nan, np.float32)])
        clouds.append(make_cloud(padded, dtype="f8", bigendian=True, height=rows, pad=4))
    stamps = [T0 + FRAME_DT_S * i for i in range(len(scans))]
    # odometry of the base; the LiDAR sits 1.1 m ahead, 1.6 m up, turned 180 degrees (/tf_static)
    base_T_lidar = np.diag([-1.0, -1.0, 1.0, 1.0])
    base_T_lidar[:3, 3] = 1.1, 0.0, 1.6
    base_poses = [p @ np.linalg.inv(base_T_lidar) for p in poses]
    bag = write_bag(tmp_path / "laps", "ros1", clouds, stamps, base_poses, pose_offset_s=0.01,
                    pose_frame="base_link", static=[("base_link", "velodyne", base_T_lidar)])
    with Client(service.url) as c:
        c.create_map("laps", geometry=TINY_GEOMETRY)
    out = tmp_path / "out"
    printed = _replay([str(bag), "--topic", "/points", "--odom-topic", "/odom", "--map", "laps", "--url",
                       service.url, "--out", str(out)], monkeypatch)
    assert f"{len(scans)} scans sent" in printed and "0 without a pose" in printed
    assert "poses of 'base_link' carried to 'velodyne' by /tf_static" in printed

    rows = (out / "closures.csv").read_text().splitlines()
    header, rows = rows[0].split(","), [dict(zip(rows[0].split(","), r.split(","), strict=True))
                                        for r in rows[1:]]
    assert header[:4] == ["query_id", "query_stamp", "keyframe_id", "keyframe_stamp"]
    assert len(rows) >= MIN_CLOSURES
    vertices, edges = parse_g2o((out / "closures.g2o").read_text())
    assert len(vertices) == len(scans)
    with Client(service.url) as c:
        keyframes = list(c.list_keyframes("laps"))
    assert len(keyframes) == len(scans)
    by_id = {kf.id: kf for kf in keyframes}
    index_of = {kf.id: kf.metadata["scan_index"] for kf in keyframes}
    for v in vertices:  # the vertices are the LiDAR's poses: the odometry carried by /tf_static
        want = poses[index_of[v.id]]
        assert (v.x, v.y) == pytest.approx(tuple(want[:2, 3]), abs=1e-6)
        assert v.theta == pytest.approx(np.arctan2(want[1, 0], want[0, 0]), abs=1e-6)
    ids = [kf.id for kf in keyframes]
    consecutive = set(zip(ids, ids[1:], strict=False))
    odometry = [e for e in edges if (e.source, e.target) in consecutive]
    loops = [e for e in edges if (e.source, e.target) not in consecutive]
    assert len(odometry) == len(scans) - 1
    assert len(loops) == len(rows)  # one EDGE_SE2 per accepted closure, in the CSV's order
    for row, edge in zip(rows, loops, strict=True):
        q, k = int(row["query_id"]), int(row["keyframe_id"])
        assert (edge.source, edge.target) == (k, q)
        assert float(row["query_stamp"]) == pytest.approx(by_id[q].timestamp)
        assert index_of[q] - index_of[k] > float(EXCLUDE_RECENT_S) / FRAME_DT_S  # never the recent past
        truth = np.linalg.inv(poses[index_of[k]]) @ poses[index_of[q]]
        assert np.linalg.norm(truth[:2, 3]) < REVISIT_M  # a true revisit
        assert np.hypot(edge.dx - truth[0, 3], edge.dy - truth[1, 3]) < POSE_ERROR_M
        assert abs(np.degrees(edge.dtheta - np.arctan2(truth[1, 0], truth[0, 0]))) < POSE_ERROR_DEG
        assert (float(row["dx"]), float(row["dy"])) == pytest.approx((edge.dx, edge.dy), abs=1e-6)
        assert np.all(np.linalg.eigvalsh(edge.information) > 0)

    png = (out / "closures.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    import matplotlib.image

    img = matplotlib.image.imread(out / "closures.png")[..., :3]
    red = (img[..., 0] > 0.7) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)
    assert red.sum() > 50 * MIN_CLOSURES  # the closures are drawn


def test_replay_sqlite3_bag_without_odometry_every_other_scan(tmp_path, drive, service):
    scans, _ = drive
    stamps = [T0 + FRAME_DT_S * i for i in range(len(scans))]
    bag = write_bag(tmp_path / "noodom", "sqlite3", [make_cloud(p) for p in scans], stamps)
    out = tmp_path / "out"
    geometry = json.dumps(TINY_GEOMETRY)
    printed = _replay([str(bag), "--topic", "/points", "--map", "blind", "--url", service.url, "--every", "2",
                       "--geometry", geometry, "--out", str(out), "--exclude-recent-s", EXCLUDE_RECENT_S])
    sent = (len(scans) + 1) // 2
    assert "created map 'blind'" in printed and f"{sent} scans sent" in printed
    with Client(service.url) as c:
        indices = [kf.metadata["scan_index"] for kf in c.list_keyframes("blind")]
    assert indices == list(range(0, len(scans), 2))
    vertices, edges = parse_g2o((out / "closures.g2o").read_text())
    rows = (out / "closures.csv").read_text().splitlines()[1:]
    assert vertices == [] and len(edges) == len(rows)  # no poses: no vertices, no odometry edges
    assert (out / "closures.png").read_bytes().startswith(b"\x89PNG")


def test_replay_skips_empty_scans_and_errors_are_one_line(tmp_path, drive, service):
    blank = make_cloud(np.full((8, 4), np.nan, np.float32))  # no finite point: skipped before sending
    out_of_view = make_cloud(np.ones((4, 4), np.float32))  # 35 degrees up: the service's empty_scan
    bag = write_bag(tmp_path / "one", "mcap", [blank, out_of_view, make_cloud(drive[0][0])],
                    [T0, T0 + 0.1, T0 + 0.2])
    args = [str(bag), "--map", "blank", "--geometry", json.dumps(TINY_GEOMETRY), "--url", service.url,
            "--out", str(tmp_path / "o")]
    printed = _replay([*args, "--topic", "/points", "--session", "blank"])
    assert "1 scans sent" in printed and "2 empty ones skipped" in printed
    result = CliRunner().invoke(app, ["replay", *args, "--topic", "/scan"])
    assert result.exit_code == 1 and "no topic '/scan'" in result.output


def test_pointcloud2_cdr_content_type_on_keyframe_and_query_routes(drive, service):
    scans, _ = drive
    cdr = [serialize_pointcloud2(make_cloud(p, height=1)) for p in scans[:3]]
    with httpx.Client(base_url=service.url, timeout=60) as c:
        assert c.post("/v1/maps", json={"name": "cdr", "geometry": TINY_GEOMETRY}).status_code == 201
        ids = []
        for i, body in enumerate(cdr):
            r = c.post("/v1/maps/cdr/keyframes", content=body, headers={"Content-Type": MEDIA},
                       params={"meta": json.dumps({"pose": pose_at(10.0 * i, 0.0)})})
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        r = c.post("/v1/maps/cdr/query", content=cdr[1], headers={"Content-Type": MEDIA},
                   params={"meta": json.dumps({"k": 3})})
        assert r.status_code == 200, r.text
        assert r.json()["hits"][0]["keyframe_id"] == ids[1]
        # multipart: the format named in the metadata
        r = c.post("/v1/maps/cdr/query", files={"scan": ("scan", cdr[2])},
                   data={"meta": json.dumps({"k": 1, "format": "ros2_pointcloud2"})})
        assert r.status_code == 200 and r.json()["hits"][0]["keyframe_id"] == ids[2]
        bad = c.post("/v1/maps/cdr/query", content=cdr[0][:40], headers={"Content-Type": MEDIA})
        assert bad.status_code == 400 and bad.json()["code"] == "bad_pointcloud2"
        assert "ends inside" in bad.json()["detail"]
    with Client(service.url) as client:  # the Python client forwards the message bytes as they are
        res = client.localize("cdr", pose_at(0.0, 0.0), scan_bytes=cdr[0], fmt="ros2_pointcloud2", add=False)
        assert res.hits[0].keyframe_id == ids[0] and res.keyframe is None
