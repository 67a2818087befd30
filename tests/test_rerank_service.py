"""Range-alignment re-ranking in the service (model/rerank.py behind POST .../query and .../localize).

In-process (TestClient with the lifespan, real SQLite and FAISS) with the tiny random-weight model: the
order and yaw of re-ranked hits are checked exactly against ``model.rerank.align_lateral`` on the same range
images, and every fallback to the descriptor's order is checked by name.
"""

import io
import json
import tarfile

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.baselines.scan_context import ScanContext
from model.range_image import range_image
from model.rerank import (
    BEV_WEIGHT,
    DESCRIPTOR_WEIGHT,
    LATERAL_OFFSETS_M,
    LATERAL_PENALTY_PER_M,
    align_lateral,
    fused_score,
    with_bev,
    with_descriptor,
)
from service import codec
from service.app import create_app
from service.config import Settings
from tests.distinct_spec import greedy_distinct
from tests.service_util import (
    TINY_GEOMETRY,
    TINY_SPEC,
    make_checkpoint,
    meta_form,
    pose_at,
    rotate_z,
    scan_files,
    synthetic_scan,
)

COLUMN_DEG = 360.0 / TINY_SPEC.width  # 5.625
N_PLACES = 8


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("model") / "tiny.pt")


def _client(tmp_path, checkpoint, **kw) -> TestClient:
    # The places lie 10 m apart, so the default separation (50 m) would reorder every list; the tests of the
    # other terms check the fused order exactly, so it is off unless a test sets it (the separation tests).
    kw.setdefault("min_separation_m", 0.0)
    return TestClient(create_app(Settings(data_dir=tmp_path / "data", model_path=checkpoint,
                                          auth_enabled=False, **kw)))


@pytest.fixture
def client(tmp_path, checkpoint):
    with _client(tmp_path, checkpoint) as c:
        yield c


def _map(c, name="town", **kw):
    r = c.post("/v1/maps", json={"name": name, "geometry": TINY_GEOMETRY, **kw})
    assert r.status_code == 201, r.text


def _places(c, name="town", n=N_PLACES) -> list[int]:
    ids = []
    for s in range(n):
        r = c.post(f"/v1/maps/{name}/keyframes", files=scan_files(synthetic_scan(s)),
                   data=meta_form(pose=pose_at(10.0 * s, 0.0), session_id="s1", timestamp=float(s)))
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    return ids


def _query(c, points, name="town", **meta) -> dict:
    r = c.post(f"/v1/maps/{name}/query", files=scan_files(points), data=meta_form(**meta))
    assert r.status_code == 200, r.text
    return r.json()


def _stored_places() -> np.ndarray:
    """The places' range images as the store gives them back (through its centimetre codec)."""
    return np.stack([codec.decode_range_image(codec.encode_range_image(range_image(synthetic_scan(s),
                                                                                   TINY_SPEC)))
                     for s in range(N_PLACES)])


def _similarities(c, points, ids: list[int]) -> np.ndarray:
    """Each place's descriptor similarity (Eq. 11) to the query, in place order, from the descriptor order."""
    plain = {h["keyframe_id"]: h["similarity"] for h in _query(c, points, k=len(ids), rerank=False)["hits"]}
    return np.array([plain[kid] for kid in ids])


def _fused_order(q_img: np.ndarray, stored: np.ndarray, similarity: np.ndarray,
                 offsets: tuple[float, ...] = LATERAL_OFFSETS_M, penalty: float = LATERAL_PENALTY_PER_M,
                 descriptor_weight: float = DESCRIPTOR_WEIGHT, bev_weight: float = BEV_WEIGHT):
    """What the service's re-ranking should compute: ``align_lateral``'s yaws, peaks and offsets, and the
    order of the penalised peak fused with the ring-key distance at the default weight (0.5) plus the
    descriptor and BEV terms."""
    yaws, scores, chosen = align_lateral(q_img, stored, TINY_SPEC, offsets, penalty)
    keys = ScanContext(TINY_SPEC).ring_keys(np.concatenate([q_img[None], stored]))
    fused = fused_score(scores - penalty * np.abs(chosen), np.linalg.norm(keys[1:] - keys[0], axis=1))
    fused = with_bev(with_descriptor(fused, similarity, descriptor_weight), _bev(q_img, stored), bev_weight)
    return yaws, scores, chosen, np.argsort(-fused, kind="stable")


def test_ring_key_weight_zero_orders_by_the_alignment_alone_and_the_index_holds_the_keys(tmp_path,
                                                                                         checkpoint):
    query = rotate_z(synthetic_scan(5), -20.0)
    q_img = range_image(query, TINY_SPEC)
    stored = _stored_places()
    _, scores, offsets = align_lateral(q_img, stored, TINY_SPEC, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M)
    with _client(tmp_path, checkpoint, rerank_ring_key_weight=0.0) as c:
        _map(c)
        ids = _places(c)
        body = _query(c, query, k=N_PLACES)
        similarity = _similarities(c, query, ids)
        fused = with_descriptor(scores - LATERAL_PENALTY_PER_M * np.abs(offsets), similarity)
        want = np.argsort(-with_bev(fused, _bev(q_img, stored)), kind="stable")
        assert [h["keyframe_id"] for h in body["hits"]] == [ids[i] for i in want]
        # every keyframe's key is in the map's index, computed at insert from the stored image
        state = c.app.state.service
        index = state.indexes.get(state.store.get_map("town").id)
        keys = ScanContext(TINY_SPEC).ring_keys(_stored_places())
        np.testing.assert_allclose(index.ring_keys_of(ids), keys, rtol=1e-6)


def _descriptor_sorted(body: dict) -> bool:
    sims = [h["similarity"] for h in body["hits"]]
    return sims == sorted(sims, reverse=True)


def test_rotated_scan_comes_back_first_with_the_alignment_yaw(client):
    _map(client)
    ids = _places(client)
    truth = 37.0  # 6.58 columns: not a whole shift
    query = rotate_z(synthetic_scan(3), truth)
    body = _query(client, query, k=N_PLACES)
    assert body["ranking"] == "range_alignment"
    top = body["hits"][0]
    assert top["keyframe_id"] == ids[3]
    assert abs(top["yaw_deg"] - truth) <= 1.5 * COLUMN_DEG
    assert body["timings"]["rerank_ms"] > 0
    # Exactly model.rerank.align_lateral with the default offsets and penalty on the same images: the query
    # projected as the service does, the stored ones through the store's centimetre codec. Every keyframe is
    # a candidate (8 < 50).
    q_img = range_image(query, TINY_SPEC)
    yaws, scores, _, want = _fused_order(q_img, _stored_places(), _similarities(client, query, ids))
    assert [h["keyframe_id"] for h in body["hits"]] == [ids[i] for i in want]
    assert [h["yaw_score"] for h in body["hits"]] == pytest.approx(scores[want], abs=1e-6)
    # the yaw: the alignment's, or BEV's where the two disagree by more than the default switch
    from model.rerank import combined_yaw

    yaws = combined_yaw(yaws, _bev_match(q_img, _stored_places()).relative_yaw_deg)
    assert [h["yaw_deg"] for h in body["hits"]] == pytest.approx(yaws[want], abs=1e-6)
    # the similarity stays the descriptor's Eq. 11 value, whatever the order
    plain = _query(client, query, k=N_PLACES, rerank=False)["hits"]
    plain = {h["keyframe_id"]: h["similarity"] for h in plain}
    assert {h["keyframe_id"]: h["similarity"] for h in body["hits"]} == pytest.approx(plain)


def test_reranking_finds_a_place_the_descriptor_ranks_lower(client):
    # With the tiny random model, scan 6 seen rotated by 60 deg is 5th by descriptor and 1st by alignment
    # (seeded: the same every run), and its hits are then not in similarity order.
    _map(client)
    ids = _places(client)
    query = rotate_z(synthetic_scan(6), 60.0)
    plain = _query(client, query, k=N_PLACES, rerank=False)
    assert plain["hits"][0]["keyframe_id"] != ids[6]
    body = _query(client, query, k=N_PLACES)
    assert body["hits"][0]["keyframe_id"] == ids[6] and not _descriptor_sorted(body)
    assert body["hits"][0]["yaw_deg"] == pytest.approx(60.0, abs=1.5 * COLUMN_DEG)


def test_every_query_of_a_stored_scan_finds_it_at_zero_yaw(client):
    _map(client)
    ids = _places(client)
    for s in range(N_PLACES):
        top = _query(client, synthetic_scan(s), k=1)["hits"][0]
        assert top["keyframe_id"] == ids[s]
        assert top["yaw_score"] == pytest.approx(1.0, abs=1e-4) and abs(top["yaw_deg"]) < COLUMN_DEG / 2


def test_localize_reranks_and_can_be_told_not_to(client):
    _map(client)
    ids = _places(client)
    meta = {"pose": pose_at(30.0, 0.0), "session_id": "s2", "timestamp": 50.0, "k": 3}
    scan = rotate_z(synthetic_scan(3), -90.0)
    r = client.post("/v1/maps/town/localize", params={"add": "false"}, files=scan_files(scan),
                    data=meta_form(**meta))
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["ranking"] == "range_alignment" and body["hits"][0]["keyframe_id"] == ids[3]
    assert body["hits"][0]["yaw_deg"] == pytest.approx(-90.0, abs=COLUMN_DEG)
    r = client.post("/v1/maps/town/localize", params={"add": "false"}, files=scan_files(scan),
                    data=meta_form(**meta, rerank=False))
    assert r.json()["ranking"] == "descriptor" and _descriptor_sorted(r.json())


def test_rerank_false_gives_the_descriptor_order(client):
    _map(client)
    _places(client)
    query = rotate_z(synthetic_scan(5), 20.0)
    body = _query(client, query, k=N_PLACES, rerank=False)
    assert body["ranking"] == "descriptor" and _descriptor_sorted(body)
    assert body["timings"]["rerank_ms"] == 0.0


def test_zero_candidates_setting_turns_it_off(tmp_path, checkpoint, monkeypatch):
    monkeypatch.setenv("CCTNET_RERANK_CANDIDATES", "0")
    with _client(tmp_path, checkpoint) as c:
        _map(c)
        _places(c)
        on = _query(c, rotate_z(synthetic_scan(5), 20.0), k=N_PLACES)  # rerank defaults to true
        assert on["ranking"] == "descriptor" and _descriptor_sorted(on)
        assert on["timings"]["rerank_ms"] == 0.0


def test_map_without_range_images_falls_back(client):
    _map(client, keep_range_images=False)
    ids = _places(client)
    body = _query(client, rotate_z(synthetic_scan(2), 45.0), k=4)
    assert body["ranking"] == "descriptor" and _descriptor_sorted(body)
    assert body["hits"][0]["keyframe_id"] == ids[2]  # column-feature yaw, as before re-ranking
    assert body["hits"][0]["yaw_deg"] == pytest.approx(45.0, abs=COLUMN_DEG)


def test_a_candidate_without_a_range_image_falls_back(client):
    # A snapshot may hold rows without a range image; imported into a map that keeps them, those rows are
    # candidates that cannot be aligned.
    _map(client)
    _places(client)
    with tarfile.open(fileobj=io.BytesIO(client.get("/v1/maps/town/snapshot").content)) as tar:
        manifest = tar.extractfile("manifest.json").read()
        rows = [json.loads(line) for line in tar.extractfile("keyframes.jsonl").read().splitlines()]
    rows[4]["range_image"] = None
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in (("manifest.json", manifest),
                           ("keyframes.jsonl", "\n".join(json.dumps(r) for r in rows).encode())):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    r = client.post("/v1/maps/import", params={"name": "mixed"}, content=buf.getvalue())
    assert r.status_code == 201, r.text
    assert r.json()["keep_range_images"] is True
    query = rotate_z(synthetic_scan(1), 30.0)
    body = _query(client, query, name="mixed", k=3)
    assert body["ranking"] == "descriptor" and _descriptor_sorted(body)
    # excluding the keyframe without an image, every candidate aligns again
    bare = [k["id"] for k in client.get("/v1/maps/mixed/keyframes").json()["items"]
            if not k["has_range_image"]]
    assert len(bare) == 1
    body = _query(client, query, name="mixed", k=3, filters={"exclude_ids": bare})
    assert body["ranking"] == "range_alignment"


def test_k_beyond_the_candidates_and_filters_under_reranking(tmp_path, checkpoint):
    # without the ring-key, descriptor and BEV terms and the lateral penalty the hits come in yaw_score order
    with _client(tmp_path, checkpoint, rerank_candidates=3, rerank_ring_key_weight=0.0,
                 rerank_lateral_penalty_per_m=0.0, rerank_ring_key_candidates=0,
                 rerank_descriptor_weight=0.0, rerank_bev_weight=0.0) as c:
        _map(c)
        ids = _places(c)
        query = rotate_z(synthetic_scan(6), 60.0)
        # k above the candidate count: max(k, 3) candidates are aligned, k come back, all distinct
        body = _query(c, query, k=6)
        got = [h["keyframe_id"] for h in body["hits"]]
        assert body["ranking"] == "range_alignment" and len(set(got)) == 6 and got[0] == ids[6]
        scores = [h["yaw_score"] for h in body["hits"]]
        assert scores == sorted(scores, reverse=True)
        # k above the map's size: every keyframe, once
        assert sorted(h["keyframe_id"] for h in _query(c, query, k=20)["hits"]) == ids
        # the filters still decide the candidates
        body = _query(c, query, k=5, filters={"exclude_ids": [ids[6], ids[5]]})
        got = [h["keyframe_id"] for h in body["hits"]]
        assert body["ranking"] == "range_alignment" and len(got) == 5 and not {ids[6], ids[5]} & set(got)
        body = _query(c, query, k=5, filters={"pose_prior": pose_at(20.0, 0.0), "radius_m": 10.5})
        assert {h["keyframe_id"] for h in body["hits"]} == {ids[1], ids[2], ids[3]}
        body = _query(c, query, k=5, session_id="s1", filters={"exclude_session_last_n": 3})
        assert not {ids[5], ids[6], ids[7]} & {h["keyframe_id"] for h in body["hits"]}
        sims = {h["keyframe_id"]: h["similarity"] for h in _query(c, query, k=8, rerank=False)["hits"]}
        cut = sorted(sims.values())[4]
        body = _query(c, query, k=8, filters={"min_similarity": cut})
        assert {h["keyframe_id"] for h in body["hits"]} == {k for k, v in sims.items() if v >= cut}


def test_only_the_descriptors_best_candidates_are_reranked(tmp_path, checkpoint):
    # rerank_candidates=3: with k=1 the top hit is the best-aligned of the descriptor's first three
    with _client(tmp_path, checkpoint, rerank_candidates=3, rerank_ring_key_candidates=0) as c:
        _map(c)
        _places(c)
        query = rotate_z(synthetic_scan(2), 10.0)
        first3 = [h["keyframe_id"] for h in _query(c, query, k=3, rerank=False)["hits"]]
        three = _query(c, query, k=3)["hits"]
        assert {h["keyframe_id"] for h in three} == set(first3)
        assert _query(c, query, k=1)["hits"][0]["keyframe_id"] == three[0]["keyframe_id"]


def test_lateral_views_order_the_hits_as_align_lateral_does(tmp_path, checkpoint):
    offsets, penalty = (0.0, -2.0, 2.0), 0.01
    query = rotate_z(synthetic_scan(4), 150.0)
    query[:, 1] -= 1.5  # taken 1.5 m to the right of where keyframe 4 was (in the query's frame)
    q_img = range_image(query, TINY_SPEC)
    # the yaw checked is the lateral view's: BEV's yaw never replaces it here (switch 180)
    with _client(tmp_path, checkpoint, rerank_lateral_offsets_m=offsets,
                 rerank_lateral_penalty_per_m=penalty, rerank_bev_yaw_switch_deg=180.0) as c:
        _map(c)
        ids = _places(c)
        body = _query(c, query, k=N_PLACES)
        similarity = _similarities(c, query, ids)
    yaws, scores, chosen, want = _fused_order(q_img, _stored_places(), similarity, offsets, penalty)
    assert (chosen != 0).any()  # the moved views decide some candidates, so the check below is not vacuous
    assert body["ranking"] == "range_alignment"
    assert [h["keyframe_id"] for h in body["hits"]] == [ids[i] for i in want]
    assert [h["yaw_score"] for h in body["hits"]] == pytest.approx(scores[want], abs=1e-6)
    assert [h["yaw_deg"] for h in body["hits"]] == pytest.approx(yaws[want], abs=1e-6)


def test_descriptor_weight_adds_the_similarity_to_the_fused_score(tmp_path, checkpoint):
    query = rotate_z(synthetic_scan(2), 70.0)
    q_img = range_image(query, TINY_SPEC)
    orders = {}
    # 20: the descriptor's spread outweighs the alignment's on these places; the BEV term is off, since at
    # its default weight it decides the order of these few places on its own
    for weight in (0.0, 20.0):
        with _client(tmp_path / str(weight), checkpoint, rerank_descriptor_weight=weight,
                     rerank_bev_weight=0.0) as c:
            _map(c)
            ids = _places(c)
            body = _query(c, query, k=N_PLACES)
            similarity = _similarities(c, query, ids)
        want = _fused_order(q_img, _stored_places(), similarity, descriptor_weight=weight, bev_weight=0.0)[3]
        assert body["ranking"] == "range_alignment"
        orders[weight] = [h["keyframe_id"] for h in body["hits"]]
        assert orders[weight] == [ids[i] for i in want]
    assert orders[0.0] != orders[20.0]  # the term changed the order, so the checks above are not vacuous


def _bev(q_img: np.ndarray, stored: np.ndarray) -> np.ndarray:
    """The BEV registration score (model/bev.py) of the query against each stored place."""
    return _bev_match(q_img, stored).score


def _bev_match(q_img: np.ndarray, stored: np.ndarray, config=None):
    from model.bev import BevConfig, occupancy, raised_points, register

    config = config or BevConfig()
    grids = np.stack([occupancy(raised_points(image, TINY_SPEC), config) for image in stored])
    return register(raised_points(q_img, TINY_SPEC), grids, config)


def test_bev_weight_adds_the_registration_score_and_reports_it(tmp_path, checkpoint):
    query = rotate_z(synthetic_scan(3), 40.0)
    query[:, 0] += 6.0  # and 6 m from where keyframe 3 was taken
    q_img = range_image(query, TINY_SPEC)
    stored = _stored_places()
    bev = _bev(q_img, stored)
    orders = {}
    for weight in (0.0, 100.0):
        with _client(tmp_path / str(weight), checkpoint, rerank_bev_weight=weight) as c:
            _map(c)
            ids = _places(c)
            body = _query(c, query, k=N_PLACES)
            similarity = _similarities(c, query, ids)
        _, scores, chosen = align_lateral(q_img, stored, TINY_SPEC, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M)
        keys = ScanContext(TINY_SPEC).ring_keys(np.concatenate([q_img[None], stored]))
        fused = fused_score(scores - LATERAL_PENALTY_PER_M * np.abs(chosen),
                            np.linalg.norm(keys[1:] - keys[0], axis=1))
        fused = with_bev(with_descriptor(fused, similarity, DESCRIPTOR_WEIGHT), bev, weight)
        want = np.argsort(-fused, kind="stable")
        assert body["ranking"] == "range_alignment"
        orders[weight] = [h["keyframe_id"] for h in body["hits"]]
        assert orders[weight] == [ids[i] for i in want]
        got_bev = [h["bev_score"] for h in body["hits"]]
        got_offset = [h["bev_offset_m"] for h in body["hits"]]
        if weight:
            assert got_bev == pytest.approx(bev[want], abs=1e-6)
            np.testing.assert_allclose(got_offset, _bev_match(q_img, stored).shift_m[want], atol=1e-6)
            # the query's sensor stood 6 m along its own x from keyframe 3's, turned by 40 deg: in keyframe
            # 3's frame that is -6 m turned back by 40 deg, and the registration finds it to a cell
            truth = -6.0 * np.array([np.cos(np.radians(40.0)), -np.sin(np.radians(40.0))])
            assert np.linalg.norm(np.array(got_offset[orders[weight].index(ids[3])]) - truth) <= 2.0
        else:
            assert got_bev == got_offset == [None] * N_PLACES  # not computed when the term is off
    assert orders[0.0] != orders[100.0]  # the term changed the order, so the checks above are not vacuous


def test_hit_yaw_is_bevs_where_it_disagrees_with_the_alignment(tmp_path, checkpoint):
    from model.rerank import combined_yaw

    query = rotate_z(synthetic_scan(3), 40.0)
    query[:, 0] += 6.0
    q_img = range_image(query, TINY_SPEC)
    stored = _stored_places()
    align_yaw = align_lateral(q_img, stored, TINY_SPEC, LATERAL_OFFSETS_M, LATERAL_PENALTY_PER_M)[0]
    bev_yaw = _bev_match(q_img, stored).relative_yaw_deg
    got = {}
    for switch in (0.0, 5.0, 180.0):  # 0: BEV's wherever the two differ; 180: the alignment's always
        with _client(tmp_path / str(switch), checkpoint, rerank_bev_yaw_switch_deg=switch) as c:
            _map(c)
            ids = _places(c)
            body = _query(c, query, k=N_PLACES)
        place = [ids.index(h["keyframe_id"]) for h in body["hits"]]
        got[switch] = [h["yaw_deg"] for h in body["hits"]]
        assert got[switch] == pytest.approx(combined_yaw(align_yaw, bev_yaw, switch)[place], abs=1e-6)
    assert got[0.0] != got[180.0]  # the places' yaws differ somewhere, so the switch was exercised
    assert got[180.0] == pytest.approx(align_yaw[place], abs=1e-6)


def test_lateral_offsets_setting_is_checked_and_read_from_json(monkeypatch):
    from pydantic import ValidationError

    monkeypatch.setenv("CCTNET_RERANK_LATERAL_OFFSETS_M", "[0, -3.6, 3.6]")
    assert Settings().rerank_lateral_offsets_m == (0.0, -3.6, 3.6)
    for bad in ("[3.6]", "[0, 1, 1]", "[]"):
        monkeypatch.setenv("CCTNET_RERANK_LATERAL_OFFSETS_M", bad)
        with pytest.raises(ValidationError, match="lateral offsets"):
            Settings()
    monkeypatch.delenv("CCTNET_RERANK_LATERAL_OFFSETS_M")
    with pytest.raises(ValidationError):
        Settings(rerank_lateral_penalty_per_m=-0.1)


def test_ring_key_candidates_join_the_descriptors_and_obey_the_filters(tmp_path, checkpoint):
    query = rotate_z(synthetic_scan(6), 60.0)
    with _client(tmp_path, checkpoint, rerank_candidates=1, rerank_ring_key_candidates=0) as c:
        _map(c)
        ids = _places(c)
        alone = _query(c, query, k=1)  # max(k, rerank_candidates) = 1 candidate
        first = _query(c, query, k=1, rerank=False)["hits"][0]["keyframe_id"]
    assert alone["hits"][0]["keyframe_id"] == first  # one candidate, the descriptor's best
    first_place = ids.index(first)
    # With k=3 the descriptor gives 3 candidates and the ring key the other 5, so the order is exactly
    # align_lateral + the ring-key fusion over all 8.
    q_img = range_image(query, TINY_SPEC)
    with _client(tmp_path / "b", checkpoint, rerank_candidates=1, rerank_ring_key_candidates=N_PLACES) as c:
        _map(c)
        ids = _places(c)
        order = _fused_order(q_img, _stored_places(), _similarities(c, query, ids))[3]
        want = [ids[i] for i in order]
        body = _query(c, query, k=3)
        assert [h["keyframe_id"] for h in body["hits"]] == want[:3]
        assert _query(c, query, k=1)["hits"][0]["keyframe_id"] == want[0]
        assert order[0] != first_place  # the ring-key candidates changed the answer
        plain = _query(c, query, k=N_PLACES, rerank=False)["hits"]
        plain = {h["keyframe_id"]: h["similarity"] for h in plain}
        assert {h["keyframe_id"]: h["similarity"] for h in body["hits"]} == pytest.approx(
            {kid: plain[kid] for kid in want[:3]})
        # a filtered-out keyframe never comes back, by descriptor or by ring key
        body = _query(c, query, k=3, filters={"exclude_ids": [want[0]]})
        assert [h["keyframe_id"] for h in body["hits"]] == want[1:4]


def test_ring_keys_are_kept_and_filled_in_at_start_up(tmp_path, checkpoint):
    import sqlite3

    query = rotate_z(synthetic_scan(6), 60.0)
    settings = {"rerank_candidates": 1, "rerank_ring_key_candidates": N_PLACES}
    with _client(tmp_path, checkpoint, **settings) as c:
        _map(c)
        _places(c)
        before = [h["keyframe_id"] for h in _query(c, query, k=3)["hits"]]
    db = sqlite3.connect(tmp_path / "data" / "cctnet.sqlite3")
    assert db.execute("SELECT COUNT(*) FROM keyframes WHERE ring_key IS NULL").fetchone()[0] == 0
    db.execute("UPDATE keyframes SET ring_key = NULL")  # as a store written before keys were kept
    db.commit()
    with _client(tmp_path, checkpoint, **settings) as c:
        assert [h["keyframe_id"] for h in _query(c, query, k=3)["hits"]] == before
        assert db.execute("SELECT COUNT(*) FROM keyframes WHERE ring_key IS NULL").fetchone()[0] == 0
        # a re-embed rebuilds the index with the keys; an imported snapshot gets its keys filled in
        assert c.post("/v1/maps/town/reembed").status_code == 200
        assert [h["keyframe_id"] for h in _query(c, query, k=3)["hits"]] == before
        archive = c.get("/v1/maps/town/snapshot")
        assert archive.status_code == 200
        r = c.post("/v1/maps/import", params={"name": "copy"}, content=archive.content)
        assert r.status_code == 201, r.text
        copy = [h["pose"] for h in _query(c, query, name="copy", k=3)["hits"]]
        assert copy == [h["pose"] for h in _query(c, query, k=3)["hits"]]
    assert db.execute("SELECT COUNT(*) FROM keyframes WHERE ring_key IS NULL").fetchone()[0] == 0
    db.close()


@pytest.mark.parametrize("rerank", [True, False])
def test_min_separation_lists_distinct_places_first(client, rerank):
    _map(client)
    ids = _places(client)  # keyframe s at x = 10 s m
    x_of = {kid: 10.0 * s for s, kid in enumerate(ids)}
    query = rotate_z(synthetic_scan(3), 25.0)
    plain = _query(client, query, k=N_PLACES, rerank=rerank, min_separation_m=0)
    order = [h["keyframe_id"] for h in plain["hits"]]
    want = [order[i] for i in greedy_distinct([x_of[kid] for kid in order], 15.0)]
    assert want != order  # the separation must move something, or this test proves nothing
    body = _query(client, query, k=N_PLACES, rerank=rerank, min_separation_m=15.0)
    assert body["ranking"] == plain["ranking"] == ("range_alignment" if rerank else "descriptor")
    assert [h["keyframe_id"] for h in body["hits"]] == want
    # the same hits, fields and all, only in another order (but the verification's: it checks the first
    # CCTNET_VERIFY_TOP hits of each order)
    verification = {"verified", "accepted", "relative_pose", "overlap_estimate"}

    def unverified(hits):
        return sorted(({k: v for k, v in h.items() if k not in verification} for h in hits),
                      key=lambda h: h["keyframe_id"])

    assert unverified(body["hits"]) == unverified(plain["hits"])
    # k smaller than the candidates: the first k of the separated order, each more than 15 m from the others
    top3 = _query(client, query, k=3, rerank=rerank, min_separation_m=15.0)
    xs = [x_of[h["keyframe_id"]] for h in top3["hits"]]
    assert [h["keyframe_id"] for h in top3["hits"]] == want[:3]
    assert min(abs(a - b) for i, a in enumerate(xs) for b in xs[i + 1:]) > 15.0


def test_min_separation_default_comes_from_the_settings_and_a_request_overrides_it(tmp_path, checkpoint):
    query = rotate_z(synthetic_scan(3), 25.0)
    with _client(tmp_path, checkpoint, min_separation_m=15.0) as c:
        _map(c)
        ids = _places(c)
        x_of = {kid: 10.0 * s for s, kid in enumerate(ids)}
        off = [h["keyframe_id"] for h in _query(c, query, k=N_PLACES, min_separation_m=0)["hits"]]
        default = [h["keyframe_id"] for h in _query(c, query, k=N_PLACES)["hits"]]
        assert default == [off[i] for i in greedy_distinct([x_of[kid] for kid in off], 15.0)] != off
        for bad in (-1.0, "far"):
            r = c.post("/v1/maps/town/query", files=scan_files(query), data=meta_form(min_separation_m=bad))
            assert r.status_code == 422, r.text
        assert c.get("/v1/maps/town").json()["stats"]["keyframes"] == N_PLACES  # bad requests lost nothing


def test_bev_grids_are_held_between_queries_and_give_the_same_scores(tmp_path, checkpoint):
    query = rotate_z(synthetic_scan(3), 40.0)
    query[:, 0] += 6.0
    want = _bev(range_image(query, TINY_SPEC), _stored_places())
    for capacity in (0, 100):
        with _client(tmp_path / str(capacity), checkpoint, bev_grid_cache_per_map=capacity) as c:
            _map(c)
            ids = _places(c)
            state = c.app.state.service
            grids = state.indexes.get(state.store.get_map("town").id).bev_grids
            assert len(grids) == 0
            for _ in range(2):  # the second query reads the grids the first one built (when held)
                body = _query(c, query, k=N_PLACES)
                got = {h["keyframe_id"]: h["bev_score"] for h in body["hits"]}
                assert [got[kid] for kid in ids] == pytest.approx(want, abs=1e-6)
                assert len(grids) == (N_PLACES if capacity else 0)
            r = c.delete(f"/v1/maps/town/keyframes/{ids[0]}")
            assert r.status_code in (200, 204), r.text
            assert len(grids) == (N_PLACES - 1 if capacity else 0)  # a deleted keyframe's grid goes too


def test_the_bev_reach_and_yaw_steps_are_settings_and_the_grids_follow_them(tmp_path, checkpoint):
    from model.bev import BevConfig
    from service.search import StoreSource

    query = rotate_z(synthetic_scan(3), 40.0)
    query[:, 0] += 6.0
    q_img = range_image(query, TINY_SPEC)
    near = BevConfig(radius_m=20.0, max_shift_m=4.0)  # too near for the 6 m shift of the query
    coarse = BevConfig(yaw_steps=4)  # 90 deg apart: the query's 40 deg turn falls between two of them
    overrides = {"default": {}, "near": {"rerank_bev_radius_m": 20.0, "rerank_bev_max_shift_m": 4.0},
                 "coarse": {"rerank_bev_yaw_steps": 4}}
    scores = {}
    for name, config in (("default", BevConfig()), ("near", near), ("coarse", coarse)):
        with _client(tmp_path / name, checkpoint, **overrides[name]) as c:
            _map(c)
            ids = _places(c)
            got = {h["keyframe_id"]: h["bev_score"] for h in _query(c, query, k=N_PLACES)["hits"]}
            state = c.app.state.service
            index = state.indexes.get(state.store.get_map("town").id)
            assert index.bev_grids.cells == config.cells
            if name == "near":  # grids of another side than the map's cache holds are refused
                with pytest.raises(ValueError, match="cache of side"):
                    StoreSource(state, index).bev_grids([], lambda ids: [], TINY_SPEC, BevConfig())
        scores[name] = [got[kid] for kid in ids]
        assert scores[name] == pytest.approx(_bev_match(q_img, _stored_places(), config).score, abs=1e-6)
    assert scores["near"][3] < scores["default"][3] - 0.05  # the settings changed the search
    assert scores["coarse"][3] < scores["default"][3] - 0.05
    for bad in ({"rerank_bev_radius_m": 1.0}, {"rerank_bev_radius_m": 0.0}, {"rerank_bev_max_shift_m": -1.0},
                {"rerank_bev_yaw_steps": 0}):
        with pytest.raises(ValueError):
            Settings(**bad)


def _places_with_copies_of_place_3(c) -> dict[int, float]:
    """A map of six places 10 m apart (x = 0, 10, ..., 50) and two more scans of place 3 a metre or less from
    it; keyframe id -> x."""
    _map(c)
    ids = _places(c, n=6)
    x_of = {kid: 10.0 * s for s, kid in enumerate(ids)}
    for x in (30.5, 31.0):
        r = c.post("/v1/maps/town/keyframes", files=scan_files(synthetic_scan(3)),
                   data=meta_form(pose=pose_at(x, 0.0), session_id="s1", timestamp=x))
        assert r.status_code == 201, r.text
        x_of[r.json()["id"]] = x
    return x_of


def test_candidate_separation_reranks_one_frame_per_place(tmp_path, checkpoint):
    query = synthetic_scan(3)  # its three stored copies share the top descriptor similarity
    chosen = {}
    for spread in (0.0, 2.0):
        with _client(tmp_path / str(spread), checkpoint, rerank_candidates=2, rerank_ring_key_candidates=0,
                     rerank_candidate_separation_m=spread) as c:
            x_of = _places_with_copies_of_place_3(c)
            order = [h["keyframe_id"] for h in _query(c, query, k=8, rerank=False)["hits"]]
            body = _query(c, query, k=2)
        assert body["ranking"] == "range_alignment"
        chosen[spread] = {h["keyframe_id"] for h in body["hits"]}  # k = candidates: the re-ranked ones
        if spread:
            want = [order[i] for i in greedy_distinct([x_of[kid] for kid in order], spread)][:2]
        else:
            want = order[:2]
        assert chosen[spread] == set(want)
        places = {round(x_of[kid] / 10) for kid in chosen[spread]}
        assert len(places) == (2 if spread else 1)  # the three copies of place 3 crowd out the rest at 0


def test_ring_key_separation_brings_in_one_frame_per_place(tmp_path, checkpoint, monkeypatch):
    from model.recognition.rescoring import Rescorer

    seen: list[list[int]] = []
    real = Rescorer.__call__

    def spy(self, source, image, spec, ids, *rest):
        seen.append(list(ids))
        return real(self, source, image, spec, ids, *rest)

    monkeypatch.setattr(Rescorer, "__call__", spy)
    query = rotate_z(synthetic_scan(3), 45.0)  # 8 whole columns: the ring key does not change
    brought = {}
    for spread in (0.0, 2.0):
        with _client(tmp_path / str(spread), checkpoint, rerank_candidates=1,
                     rerank_candidate_separation_m=0.0, rerank_ring_key_candidates=2,
                     rerank_ring_key_separation_m=spread) as c:
            assert c.app.state.service.settings.rerank_ring_key_separation_m == spread
            x_of = _places_with_copies_of_place_3(c)
            seen.clear()
            assert _query(c, query, k=1)["ranking"] == "range_alignment"
        (candidates,) = seen
        brought[spread] = [x_of[kid] for kid in candidates[1:]]  # after the descriptor's one
        assert len(candidates) == len(set(candidates)) <= 3
    assert all(abs(x - 30.0) <= 1.0 for x in brought[0.0]) and len(brought[0.0]) == 2  # near-copies
    assert brought[2.0] and all(abs(a - b) > 2.0 for a in brought[2.0] for b in brought[2.0] if a != b)
    assert len({round(x) for x in brought[2.0]}) == len(brought[2.0])  # one frame per place


def test_ring_key_separation_default_is_the_models():
    from model.rerank import RERANK_CANDIDATES, RING_KEY_SEPARATION_M

    settings = Settings()
    assert settings.rerank_ring_key_separation_m == RING_KEY_SEPARATION_M > 0
    assert settings.rerank_candidates == RERANK_CANDIDATES
    with pytest.raises(ValueError, match="rerank_ring_key_separation_m"):
        Settings(rerank_ring_key_separation_m=-1.0)


def test_the_top_hit_goes_to_the_nearest_frame_that_places_the_query_alike(tmp_path, checkpoint):
    # place 3 is mapped from three other spots: 3.6 m to the side (which the lateral views align best, so
    # it scores first), 1.5 m ahead (its scan noisier, so it scores a little lower) and 6 m ahead. The query
    # is place 3's scan from place 3 itself. Every registration places the query near (30, 0), and the frame
    # 1.5 m ahead stands nearest there, so with the tolerance on it takes the top spot from the side one.
    base = synthetic_scan(3)
    spots = {"side": (0.0, 3.6), "near": (1.5, 0.0), "far": (6.0, 0.0)}
    lists = {}
    for tolerance in (0.0, 8.0):
        # the ring-key and descriptor terms off, so the fused order is the alignment's and BEV's alone
        with _client(tmp_path / str(tolerance), checkpoint, rerank_nearest_tolerance_m=tolerance,
                     rerank_ring_key_weight=0.0, rerank_descriptor_weight=0.0) as c:
            _map(c)
            names = {}
            for s in (s for s in range(N_PLACES) if s != 3):
                r = c.post("/v1/maps/town/keyframes", files=scan_files(synthetic_scan(s)),
                           data=meta_form(pose=pose_at(10.0 * s, 0.0), session_id="s1", timestamp=float(s)))
                names[r.json()["id"]] = f"place {s}"
            for name, (dx, dy) in spots.items():
                points = base.copy()
                points[:, :2] -= (dx, dy)
                if name == "near":
                    points[:, :2] += np.random.default_rng(0).normal(0.0, 0.6, (len(points), 2))
                r = c.post("/v1/maps/town/keyframes", files=scan_files(points),
                           data=meta_form(pose=pose_at(30.0 + dx, dy), session_id="s1", timestamp=10.0))
                names[r.json()["id"]] = name
            hits = _query(c, base, k=N_PLACES)["hits"]
        lists[tolerance] = [names[h["keyframe_id"]] for h in hits]
        if tolerance == 0.0:
            placed = np.array([np.array(h["pose"]["position"][:2]) + h["bev_offset_m"] for h in hits])
            agree = [names[h["keyframe_id"]] for h, p in zip(hits, placed, strict=True)
                     if np.linalg.norm(p - placed[0]) <= 8.0]
    assert lists[0.0][0] == "side" and set(spots) <= set(agree)  # the scenario holds as described
    swapped = list(lists[0.0])
    first, near = 0, swapped.index("near")
    swapped[first], swapped[near] = swapped[near], swapped[first]
    assert lists[8.0] == swapped and lists[8.0][0] == "near"
