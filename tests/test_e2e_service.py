"""End to end: a real uvicorn process on a free loopback port, driven through service.client.

With the random-weight tiny model only the mechanics are checked: an inserted scan queried again comes
back first with similarity ~1, answers survive a SIGKILL and restart, concurrent robots share forward
passes, and errors arrive as typed exceptions.
"""

import asyncio

import numpy as np
import pytest

from service.client import AsyncClient, BadRequest, Client, Conflict, NotFound
from service.process import ServiceProcess
from tests.service_util import TINY_GEOMETRY, make_checkpoint, pose_at, synthetic_scan

pytestmark = pytest.mark.e2e
N_KEYFRAMES = 200
BATCH = 25
PROBES = (0, 37, 111, 199)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    model = make_checkpoint(root / "tiny.pt")
    with ServiceProcess(root / "data", model, extra_env={"CCTNET_BATCH_MAX_WAIT_MS": "20"}) as svc:
        yield svc


def _answers(client):
    out = {}
    for i in PROBES:
        res = client.query("town", synthetic_scan(i), k=5)
        out[i] = [(h.keyframe_id, round(h.similarity, 5)) for h in res.hits]
    return out


def test_map_200_keyframes_query_restart_kill(service):
    with Client(service.url) as c:
        assert c.health() and c.ready()
        c.create_map("town", geometry=TINY_GEOMETRY, index_kind="hnsw")
        with pytest.raises(Conflict):
            c.create_map("town", geometry=TINY_GEOMETRY)
        ids = []
        for start in range(0, N_KEYFRAMES - 10, BATCH):
            stop = min(start + BATCH, N_KEYFRAMES - 10)
            items = [{"points": synthetic_scan(i), "pose": pose_at(float(i), 0.0), "timestamp": float(i),
                      "session_id": "run1", "metadata": {"frame": i}} for i in range(start, stop)]
            ids += [k.id for k in c.add_keyframes("town", items)]
        for i in range(N_KEYFRAMES - 10, N_KEYFRAMES):
            ids.append(c.add_keyframe("town", pose_at(float(i), 0.0), synthetic_scan(i), timestamp=float(i),
                                      session_id="run1", metadata={"frame": i}).id)
        assert c.get_map("town").keyframes == N_KEYFRAMES
        assert [k.id for k in c.list_keyframes("town", page_size=64)] == ids
        before = _answers(c)
        for i in PROBES:
            top_id, top_sim = before[i][0]
            assert top_id == ids[i] and top_sim == pytest.approx(1.0, abs=1e-4)
        res = c.query("town", synthetic_scan(5), k=3, session_id="run1", timestamp=5.0,
                      filters={"exclude_session_within_s": 3.0})
        assert len(res.hits) == 3 and all(abs(h.timestamp - 5.0) >= 3.0 for h in res.hits)
        assert set(res.timings) == {"decode_ms", "encode_ms", "search_ms", "rerank_ms", "total_ms"}
        assert res.ranking == "range_alignment"
        with pytest.raises(NotFound) as err:
            c.query("nowhere", synthetic_scan(1))
        assert err.value.code == "map_not_found"
        with pytest.raises(BadRequest) as err:
            c.query("town", scan_bytes=b"\x00" * 10)
        assert (err.value.status, err.value.code) == (400, "bad_kitti_bin")

        extra = c.add_keyframe("town", pose_at(-5.0, 0.0), synthetic_scan(9999), timestamp=-1.0).id
        before = _answers(c)

    # SIGKILL, no graceful shutdown: everything acknowledged, the last write included, must be back.
    service.kill()
    service.start()
    with Client(service.url) as c:
        assert c.get_map("town").keyframes == N_KEYFRAMES + 1
        assert c.get_keyframe("town", extra).timestamp == -1.0
        assert _answers(c) == before
        assert c.query("town", synthetic_scan(9999), k=1).hits[0].keyframe_id == extra


def test_concurrent_robots_share_forward_passes(service):
    async def robot(client, r):
        return [await client.query("town", synthetic_scan(100 + r), k=1) for _ in range(2)]

    async def fleet():
        async with AsyncClient(service.url) as client:
            return await asyncio.gather(*(robot(client, r) for r in range(8)))

    def batch_counts() -> tuple[float, float]:
        with Client(service.url) as c:
            text = c._call("GET", "/metrics").text
        counts = {line.split()[0]: float(line.split()[1]) for line in text.splitlines()
                  if line.startswith("cctnet_inference_batch_size_")}
        return counts["cctnet_inference_batch_size_count"], counts["cctnet_inference_batch_size_sum"]

    batches_before, scans_before = batch_counts()
    results = asyncio.run(fleet())
    assert all(res[0].hits[0].similarity == pytest.approx(1.0, abs=1e-4) for res in results)
    batches_after, scans_after = batch_counts()
    # the 16 queries of the fleet went through fewer forward passes than queries
    assert scans_after - scans_before == 16
    assert batches_after - batches_before < 16


def test_snapshot_import_through_the_client(service):
    with Client(service.url) as c:
        archive = c.snapshot("town")
        copy = c.import_map(archive, name="town-copy")
        assert copy.keyframes == c.get_map("town").keyframes
        q = synthetic_scan(37)
        a = [h.similarity for h in c.query("town", q, k=3).hits]
        b = [h.similarity for h in c.query("town-copy", q, k=3).hits]
        np.testing.assert_allclose(a, b, atol=1e-6)
        c.delete_map("town-copy")
        assert [m.name for m in c.list_maps()] == ["town"]
