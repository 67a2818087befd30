"""The per-map caches of the re-scoring's and the verification's keyframe inputs (service/alignment_cache.py,
service/verification_cache.py): they give back exactly what they were given, forget deleted keyframes, and
a service holding them answers every query with exactly the hits of a service that holds nothing."""

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.rerank import COLUMN_POOL, ROW_POOL, alignment_input
from service.alignment_cache import AlignmentInputCache
from service.app import create_app
from service.config import Settings
from service.index import Entry, MapIndex
from service.verification_cache import VerificationCloudCache
from tests.service_util import (
    TINY_GEOMETRY,
    make_checkpoint,
    meta_form,
    pose_at,
    rotate_z,
    scan_files,
    synthetic_scan,
)

PLACES = 8


def _pooled(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((4, 10)).astype(np.float32)


def test_alignment_inputs_come_back_exactly_read_only_and_least_recently_used_go_first() -> None:
    cache = AlignmentInputCache(capacity=2, row_pool=ROW_POOL, column_pool=COLUMN_POOL)
    cache.put_many({1: ((16, 20), _pooled(1)), 2: ((16, 20), _pooled(2))})
    got = cache.get_many([1, 2, 9])
    assert sorted(got) == [1, 2]
    assert got[1][0] == (16, 20) and np.array_equal(got[1][1], _pooled(1))
    with pytest.raises(ValueError):
        got[1][1][0, 0] = 5.0  # shared with later queries: read-only
    cache.get_many([1])  # 2 is now the least recently used
    cache.put_many({3: ((16, 20), _pooled(3))})
    assert sorted(cache.get_many([1, 2, 3])) == [1, 3] and cache.nbytes == 2 * _pooled(0).nbytes
    off = AlignmentInputCache(capacity=0, row_pool=ROW_POOL, column_pool=COLUMN_POOL)
    off.put_many({1: ((16, 20), _pooled(1))})
    assert off.get_many([1]) == {} and len(off) == 0
    with pytest.raises(ValueError):
        AlignmentInputCache(capacity=-1, row_pool=ROW_POOL, column_pool=COLUMN_POOL)


def test_pooling_one_image_gives_the_floats_of_pooling_the_stack() -> None:
    # the cache pools keyframe by keyframe, the re-scoring used to pool all candidates at once
    images = np.random.default_rng(0).uniform(-1.0, 80.0, (7, 64, 900)).astype(np.float32)
    stacked = alignment_input(images, ROW_POOL, COLUMN_POOL)
    for i, image in enumerate(images):
        assert np.array_equal(alignment_input(image, ROW_POOL, COLUMN_POOL), stacked[i])


def test_verification_clouds_lru_and_deleted_keyframes_go() -> None:
    cache = VerificationCloudCache(capacity=2)
    cache["a", 1], cache["a", 2] = "one", "two"
    assert cache.get(("a", 1)) == "one" and cache.get(("b", 1)) is None
    cache["a", 3] = "three"  # 2 was the least recently used
    assert cache.get(("a", 2)) is None and len(cache) == 2
    index = MapIndex(4, alignment_capacity=5, verification_capacity=5)
    index.add([Entry(k, np.eye(4, dtype=np.float32)[k], np.zeros(3), float(k), "s") for k in (1, 2)])
    index.alignment_inputs.put_many({1: ((16, 20), _pooled(1)), 2: ((16, 20), _pooled(2))})
    index.verification_clouds["a", 1] = index.verification_clouds["b", 1] = "one"
    index.verification_clouds["a", 2] = "two"
    assert index.remove([1]) == 1
    assert sorted(index.alignment_inputs.get_many([1, 2])) == [2]
    assert len(index.verification_clouds) == 1 and index.verification_clouds.get(("a", 2)) == "two"
    with pytest.raises(ValueError):
        VerificationCloudCache(capacity=-1)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


def _service(tmp_path, checkpoint, held: bool) -> TestClient:
    capacity = {} if held else {"alignment_cache_per_map": 0, "verification_cache_per_map": 0,
                                "bev_grid_cache_per_map": 0}
    return TestClient(create_app(Settings(data_dir=tmp_path / "data", model_path=checkpoint,
                                          auth_enabled=False, min_separation_m=0.0, **capacity)))


def test_a_service_holding_the_inputs_answers_exactly_as_one_holding_none(tmp_path, checkpoint) -> None:
    queries = [rotate_z(synthetic_scan(3), 40.0), synthetic_scan(5), rotate_z(synthetic_scan(1), -75.0)]
    answers = {}
    for held in (False, True):
        with _service(tmp_path / str(held), checkpoint, held) as c:
            assert c.post("/v1/maps", json={"name": "town", "geometry": TINY_GEOMETRY}).status_code == 201
            ids = []
            for s in range(PLACES):
                r = c.post("/v1/maps/town/keyframes", files=scan_files(synthetic_scan(s)),
                           data=meta_form(pose=pose_at(10.0 * s, 0.0), session_id="s1", timestamp=float(s)))
                assert r.status_code == 201, r.text
                ids.append(r.json()["id"])
            state = c.app.state.service
            index = state.indexes.get(state.store.get_map("town").id)
            bodies = []
            for _ in range(2):  # the second round reads what the first one held
                for points in queries:
                    r = c.post("/v1/maps/town/query", files=scan_files(points), data=meta_form(k=PLACES))
                    assert r.status_code == 200, r.text
                    assert r.json()["ranking"] == "range_alignment"
                    bodies.append(r.json()["hits"])
            answers[held] = bodies
            assert len(index.alignment_inputs) == (PLACES if held else 0)
            verified = len(index.verification_clouds)
            assert (verified >= 5) if held else verified == 0
            assert c.delete(f"/v1/maps/town/keyframes/{ids[3]}").status_code in (200, 204)
            assert len(index.alignment_inputs) == (PLACES - 1 if held else 0)  # a deleted keyframe goes
            assert ids[3] not in index.alignment_inputs.get_many([ids[3]])
    for off, on in zip(answers[False], answers[True], strict=True):
        assert on == off  # every field of every hit, floats included, bit for bit
    assert any(h["verified"] for body in answers[True] for h in body)
