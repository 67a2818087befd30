"""Real LiDAR through the service's own path: the bundled model, real SQLite and FAISS, genuine revisits.

``os0_loop`` (../shared/data/real/README.md) is a real 64-beam +-45 deg recording with ground-truth poses.
A map holds every third frame of the drive; each query is a later frame whose database (frames more than
20 m of path earlier) holds a keyframe within 5 m, a genuine revisit, not the same pass. The test pins what
the service answers on real data: the right place among the top hits for most revisits, the verified
relative pose of every accepted hit close to the ground truth, and no accepted hit far from the query.
Test data only: nothing here trains, tunes or selects anything. Skips where ../shared is absent.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from tests.service_util import meta_form, scan_files

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "os0_loop"
pytestmark = pytest.mark.skipif(not (REAL / "poses.txt").exists(),
                                reason=f"real recordings not present at {REAL} (../shared/data/real)")

GEOMETRY = {"beams": 64, "width": 900, "fov_up_deg": 45.0, "fov_down_deg": 45.0, "max_range": 80.0}
PATH_EXCLUSION_M = 20.0  # a revisit, not the same pass
REVISIT_RADIUS_M = 5.0
KEYFRAME_STEP = 3
QUERIES = 6
TOP_K = 5


def _points(frame: int) -> np.ndarray:
    z = np.load(REAL / f"{frame:06d}.npz")
    xyz = z["xyz_cm"].astype(np.float32) / 100.0
    return np.concatenate([xyz, z["intensity"].astype(np.float32)[:, None]], axis=1)


def _poses() -> np.ndarray:
    rows = np.loadtxt(REAL / "poses.txt").reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows
    return poses


def _revisit_queries(poses: np.ndarray, keyframes: list[int]) -> list[int]:
    """Frames (not keyframes) with a keyframe within REVISIT_RADIUS_M more than PATH_EXCLUSION_M of path
    earlier, evenly spread over all such frames."""
    xyz = poses[:, :3, 3]
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    kf = np.array(keyframes)
    found = []
    for q in range(len(poses)):
        if q in keyframes:
            continue
        earlier = kf[path[kf] < path[q] - PATH_EXCLUSION_M]
        if len(earlier) and np.linalg.norm(xyz[earlier] - xyz[q], axis=1).min() <= REVISIT_RADIUS_M:
            found.append(q)
    pick = np.linspace(0, len(found) - 1, min(QUERIES, len(found))).round().astype(int)
    return [found[i] for i in pick]


def _path(poses: np.ndarray) -> np.ndarray:
    xyz = poses[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])


@pytest.mark.timeout(900)  # 60 real scans through the shipped model: 4.5 min on a busy 2-core machine
def test_real_revisits_are_found_and_accepted_hits_are_right(tmp_path) -> None:
    """The drive as a robot sends it: every third frame added in order, each chosen revisit queried when
    it comes, so the map holds only earlier frames; the path travelled stands in for time, so the session
    filter is the distance-travelled exclusion."""
    poses = _poses()
    path = _path(poses)
    keyframes = list(range(0, len(poses), KEYFRAME_STEP))
    queries = _revisit_queries(poses, keyframes)
    assert len(queries) == QUERIES
    settings = Settings(data_dir=tmp_path, auth_enabled=False, max_points=200_000, max_body_bytes=8_000_000)
    found, accepted = 0, []
    with TestClient(create_app(settings)) as client:
        assert client.post("/v1/maps", json={"name": "os0", "geometry": GEOMETRY}).status_code == 201
        for f in range(len(poses)):
            if f in queries:
                meta = {"k": TOP_K, "session_id": "drive", "timestamp": float(path[f]),
                        "filters": {"exclude_session_within_s": PATH_EXCLUSION_M}}
                r = client.post("/v1/maps/os0/query", files=scan_files(_points(f)),
                                data={"meta": json.dumps(meta)})
                assert r.status_code == 200, r.text
                hits = r.json()["hits"]
                assert hits, f"query {f}: no hits"
                assert all(path[f] - h["timestamp"] > PATH_EXCLUSION_M for h in hits)  # the filter held
                xyz = np.array([h["pose"]["position"] for h in hits])
                found += bool((np.linalg.norm(xyz - poses[f, :3, 3], axis=1) <= REVISIT_RADIUS_M).any())
                accepted += [(f, h) for h in hits if h.get("accepted")]
            if f in keyframes:
                r = client.post("/v1/maps/os0/keyframes", files=scan_files(_points(f)),
                                data=meta_form(pose={"matrix": poses[f].tolist()}, timestamp=float(path[f]),
                                               session_id="drive"))
                assert r.status_code == 201, r.text
    print(f"os0_loop: {found} of {len(queries)} genuine revisits among the top {TOP_K}; "
          f"{len(accepted)} accepted hits")
    assert found >= QUERIES - 2
    for q, h in accepted:
        truth = np.linalg.inv(np.array(h["pose"]["matrix"])) @ poses[q]  # keyframe_T_query
        estimate = np.array(h["relative_pose"]["matrix"])
        assert np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) < 0.5, (q, h["keyframe_id"])
        cos = (np.trace(estimate[:3, :3].T @ truth[:3, :3]) - 1.0) / 2.0
        assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < 2.0, (q, h["keyframe_id"])
