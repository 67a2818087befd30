"""The recogniser (service/search.py over model/recognition) answers exactly as ``operations.search``."""

import anyio
import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.range_image import range_image
from service import operations as ops
from service import search as place_search
from service.app import create_app
from service.config import Settings
from service.schemas import QueryFilters
from tests.service_util import TINY_GEOMETRY, TINY_SPEC, make_checkpoint, meta_form, pose_at, rotate_z, \
    scan_files, synthetic_scan


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


def _fill(c) -> None:
    assert c.post("/v1/maps", json={"name": "town", "geometry": TINY_GEOMETRY}).status_code == 201
    rng = np.random.default_rng(3)
    for i in range(48):
        place = i % 16  # three passes over 16 places, near-copies 1-3 m apart
        x, y = 4.0 * place + rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5)
        pts = rotate_z(synthetic_scan(place), float(rng.uniform(-30, 30)))
        r = c.post("/v1/maps/town/keyframes", files=scan_files(pts),
                   data=meta_form(pose=pose_at(x, y, float(rng.uniform(-180, 180))), session_id=f"s{i // 16}",
                                  timestamp=float(i)))
        assert r.status_code == 201, r.text


@pytest.mark.parametrize("settings", [
    {},
    {"rerank_candidates": 6, "rerank_ring_key_candidates": 3, "min_separation_m": 5.0},
    {"rerank_candidates": 5, "rerank_ring_key_candidates": 4, "rerank_ring_key_separation_m": 0.0,
     "rerank_candidate_separation_m": 0.0, "rerank_nearest_tolerance_m": 30.0},
    {"rerank_candidates": 8, "rerank_bev_weight": 0.0, "rerank_lateral_offsets_m": (0.0,)},
])
def test_new_search_is_operations_search(tmp_path, checkpoint, settings):
    config = Settings(data_dir=tmp_path / "data", model_path=checkpoint, auth_enabled=False,
                      encoder_backend="torch", rerank_bev_radius_m=30.0, rerank_bev_max_shift_m=20.0, **settings)
    with TestClient(create_app(config)) as c:
        _fill(c)
        state = c.app.state.service
        record = ops.get_map(state, "town")
        for seed, (rerank, k, sep, filt) in enumerate([(True, 10, None, {}), (True, 3, 0.0, {}),
                                                       (False, 5, None, {}), (True, 7, 3.0,
                                                       {"exclude_session_within_s": 5.0})]):
            pts = rotate_z(synthetic_scan(seed * 3 % 16), 17.0 * seed)
            image = range_image(pts, TINY_SPEC)
            descriptor, features = state.model.encode(image[None])
            query = ops.Embedded(image, descriptor[0], features[0])
            filters = QueryFilters(**filt)

            async def both(query=query, rerank=rerank, k=k, sep=sep, filters=filters):
                old = await ops.search(state, record, query, k, filters, "s1", 20.0, ops.Clock(), rerank=rerank,
                                       min_separation_m=sep)
                new = await place_search.search(state, record, query.image, query.descriptor, query.features,
                                                k, filters, "s1", 20.0, {}, rerank=rerank, min_separation_m=sep)
                return old, new

            old, new = anyio.run(both)
            assert new.ranking == old.ranking
            assert [h.model_dump() for h in new.hits] == [h.model_dump() for h in old.hits]
            assert len(new.hits) == k
