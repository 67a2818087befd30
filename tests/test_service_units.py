"""Unit tests of the service's parts: FAISS index, SQLite store, codec, micro-batching encoder, settings."""

import asyncio
import threading
import time

import numpy as np
import pytest

from service import codec
from service.config import Settings
from service.encoder import BatchEncoder
from service.index import Entry, MapIndex
from service.store.base import Embedding, MapExists, NewKeyframe
from service.store.sqlite import SqliteMapStore


def _unit(rng, n, d=8):
    v = rng.normal(size=(n, d)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _entries(vecs, sessions=None, times=None, xs=None):
    n = len(vecs)
    sessions = sessions or ["s"] * n
    times = times if times is not None else list(range(n))
    xs = xs if xs is not None else list(range(n))
    return [
        Entry(100 + i, vecs[i], np.array([xs[i], 0.0, 0.0]), float(times[i]), sessions[i]) for i in range(n)
    ]


# ----------------------------------------------------------------------------------------------- index
@pytest.mark.parametrize("kind", ["flat", "hnsw"])
def test_index_ranks_by_eq11_similarity(kind):
    rng = np.random.default_rng(0)
    vecs = _unit(rng, 50)
    index = MapIndex(8, kind)
    index.add(_entries(vecs))
    q = vecs[7]
    hits = index.search(q, 5)
    expected = np.argsort(-(vecs @ q))[:5]
    assert [h[0] for h in hits] == [100 + int(i) for i in expected]
    for (_, sim), i in zip(hits, expected, strict=True):
        assert sim == pytest.approx((float(vecs[i] @ q) + 1) / 2, abs=1e-5)
    assert hits[0][1] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("kind", ["flat", "hnsw"])
def test_index_remove_and_filters(kind):
    rng = np.random.default_rng(1)
    vecs = _unit(rng, 20)
    index = MapIndex(8, kind)
    index.add(_entries(vecs, sessions=["a"] * 10 + ["b"] * 10))
    assert index.remove([107, 999]) == 1 and len(index) == 19
    assert 107 not in [h[0] for h in index.search(vecs[7], 19)]
    # Filters that exclude everything but a few: the search widens until it finds them.
    mask = lambda: index.excluded_positions("a", None, None, 9, [], None, None)  # noqa: E731
    got = index.search(vecs[0], 19, mask)
    assert sorted(h[0] for h in got) == list(range(110, 120))  # session a's last 9 (of 9 left) gone
    near = lambda: index.excluded_positions(None, None, None, None, [], np.array([3.0, 0, 0]), 1.0)  # noqa: E731
    assert sorted(h[0] for h in index.search(vecs[0], 10, near)) == [102, 103, 104]
    within = lambda: index.excluded_positions("b", 15.0, 2.0, None, [116], None, None)  # noqa: E731
    ids = {h[0] for h in index.search(vecs[0], 19, within)}
    assert not {114, 115, 116} & ids and 113 in ids and 117 in ids and 114 not in ids
    sims = [s for _, s in index.search(vecs[0], 19)]
    cut = sims[4]
    assert len(index.search(vecs[0], 19, None, min_similarity=cut)) == 5


def test_ring_key_candidates_as_distinct_places():
    from model.recognition.candidates import RingKeyCandidates
    from service.search import MapIndexAdapter, StoreSource

    xs = [0.0, 0.5, 1.0, 20.0, 20.5, 40.0, 60.0, 80.0]  # ids 100-102 one place, 103-104 another
    index = MapIndex(8)
    vecs = _unit(np.random.default_rng(2), len(xs))
    index.add([Entry(e.keyframe_id, e.descriptor, e.position, e.timestamp, e.session_id,
                     np.array([0.1 * (i + 1)], np.float32)) for i, e in enumerate(_entries(vecs, xs=xs))])
    key, q = np.zeros(1, np.float32), vecs[0]

    def ids(count, separation, skip=frozenset(), excluded=None):
        excluded = excluded or (lambda: np.zeros(len(xs), dtype=bool))
        return [kid for kid, _ in _ring_key_candidates(count, separation, skip, excluded)]

    def _ring_key_candidates(count, separation, skip, excluded):
        return RingKeyCandidates(count, separation)(MapIndexAdapter(index, excluded, 0.0),
                                                    StoreSource(None, index), key, q, set(skip))

    assert ids(3, 0.0) == [100, 101, 102]  # the nearest by key: one place three times
    assert ids(3, 5.0) == [100, 103, 105]  # one per place, nearest by key first
    assert ids(3, 5.0, skip={100}) == [103, 105]  # a skipped keyframe still suppresses its near-copies
    assert ids(3, 0.0, skip={100}) == [101, 102, 103]  # without separation, count new ones
    without_103 = np.array([False, False, False, True] + [False] * 4)
    assert ids(3, 5.0, excluded=lambda: without_103) == [100, 104, 105]
    assert ids(9, 200.0) == [100, 101, 102, 103, 104, 105, 106, 107]  # one place: the rest fill up in order
    similarity = dict(_ring_key_candidates(3, 5.0, set(), lambda: np.zeros(8, bool)))
    assert similarity[100] == pytest.approx(1.0, abs=1e-6)  # Eq. 11 of the descriptor, as the index gives


def test_index_rejects_wrong_dimension():
    index = MapIndex(8)
    with pytest.raises(ValueError):
        index.add([Entry(1, np.ones(4, np.float32), np.zeros(3), 0.0, "")])
    assert index.search(np.ones(8, np.float32), 3) == []


# ----------------------------------------------------------------------------------------------- store
def _frame(i, dim=8, image=True):
    return NewKeyframe(
        pose=np.eye(4) + np.diag([0, 0, 0, 0]),
        timestamp=float(i),
        robot_id="r",
        session_id="s",
        tags=["x"],
        metadata={"i": i},
        descriptor=np.full(dim, i, np.float32),
        column_features=codec.encode_features(np.full((2, 4), i)),
        range_image=codec.encode_range_image(np.full((2, 4), 3.0)) if image else None,
        model_checksum="m1",
    )


def test_store_roundtrip_survives_reopen(tmp_path):
    store = SqliteMapStore(tmp_path / "db.sqlite3")
    assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    m = store.create_map("town", {"beams": 2}, "flat", "d", True, "m1")
    with pytest.raises(MapExists):
        store.create_map("town", {}, "flat", "", True, "m1")
    added = store.add_keyframes(m.id, [_frame(i) for i in range(3)])
    assert [k.timestamp for k in added] == [0, 1, 2]
    store.update_embeddings(m.id, [Embedding(added[0].id, np.zeros(8, np.float32), b"f")], "m2")
    store.close()
    store = SqliteMapStore(tmp_path / "db.sqlite3")
    m2 = store.get_map("town")
    assert m2.model_checksum == "m2"
    kfs = list(store.iter_keyframes(m2.id))
    assert [k.metadata for k in kfs] == [{"i": 0}, {"i": 1}, {"i": 2}]
    np.testing.assert_array_equal(kfs[1].descriptor, np.full(8, 1, np.float32))
    assert store.get_column_features([kfs[0].id]) == {kfs[0].id: b"f"}
    assert store.map_stats(m2.id)[0] == 3
    store.delete_map(m2.id)
    assert store.get_map("town") is None and store.map_stats(m2.id) == (0, 0)
    store.close()


def test_store_batch_insert_rolls_back_on_failure(tmp_path):
    store = SqliteMapStore(tmp_path / "db.sqlite3")
    m = store.create_map("town", {}, "flat", "", True, "m1")
    bad = NewKeyframe(**{**_frame(1).__dict__, "metadata": {"x": object()}})  # not JSON-serialisable
    with pytest.raises(TypeError):
        store.add_keyframes(m.id, [_frame(0), bad])
    assert store.map_stats(m.id) == (0, 0)
    store.close()


def test_store_creates_a_map_with_its_keyframes_in_one_transaction(tmp_path):
    store = SqliteMapStore(tmp_path / "db.sqlite3")
    m = store.create_map("copy", {}, "flat", "", True, "m1", keyframes=[_frame(0), _frame(1)])
    assert store.map_stats(m.id)[0] == 2
    bad = NewKeyframe(**{**_frame(1).__dict__, "metadata": {"x": object()}})  # not JSON-serialisable
    with pytest.raises(TypeError):
        store.create_map("half", {}, "flat", "", True, "m1", keyframes=[_frame(0), bad])
    assert store.get_map("half") is None  # neither the map nor its first keyframe was written
    store.close()


def test_acknowledged_write_survives_a_killed_process(tmp_path):
    """A child process commits and is SIGKILLed without closing; the rows are there afterwards."""
    import multiprocessing as mp
    import os
    import signal

    path = tmp_path / "db.sqlite3"
    ready = mp.get_context("fork").Event()

    def child():
        s = SqliteMapStore(path)
        m = s.create_map("town", {}, "flat", "", True, "m1")
        s.add_keyframes(m.id, [_frame(i) for i in range(5)])
        ready.set()
        time.sleep(60)

    proc = mp.get_context("fork").Process(target=child)
    proc.start()
    assert ready.wait(30)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join()
    store = SqliteMapStore(path)
    assert store.map_stats(store.get_map("town").id)[0] == 5
    store.close()


# ----------------------------------------------------------------------------------------------- codec
def test_codec_roundtrips():
    img = np.array([[-1.0, 0.004, 12.346], [80.0, -1.0, 654.0]], np.float32)
    back = codec.decode_range_image(codec.encode_range_image(img))
    np.testing.assert_array_equal(back <= 0, [[True, False, False], [False, True, False]])
    np.testing.assert_allclose(back[back > 0], [0.01, 12.35, 80.0, 654.0], atol=0.005 + 1e-6)
    feat = np.random.default_rng(0).normal(size=(4, 9)).astype(np.float32)
    np.testing.assert_allclose(codec.decode_features(codec.encode_features(feat)), feat, rtol=1e-3, atol=1e-3)
    with pytest.raises(codec.CodecError):
        codec.decode_features(b"\x01\x00\x00\x00\x02\x00\x00\x00garbage")
    with pytest.raises(codec.CodecError):
        codec.decode_features(codec.encode_features(feat)[:8] + codec.encode_features(feat[:2])[8:])


# ----------------------------------------------------------------------------------------------- encoder
class _FakeModel:
    """Descriptor = mean range; features = the image's first row. Records batch sizes; slow on purpose."""

    def __init__(self, fail=False):
        self.batches = []
        self.fail = fail
        self.thread = None

    def encode(self, imgs):
        self.thread = threading.current_thread().name
        self.batches.append(len(imgs))
        if self.fail:
            raise RuntimeError("boom")
        time.sleep(0.02)
        return imgs.mean(axis=(1, 2))[:, None], imgs[:, :1, :]


def test_encoder_micro_batches_concurrent_requests():
    model = _FakeModel()
    sizes = []
    enc = BatchEncoder(model, max_batch=8, max_wait_s=0.05, on_batch=sizes.append)
    enc.start()

    async def go():
        imgs = [np.full((2, 3), float(i), np.float32) for i in range(20)]
        return await asyncio.gather(*(enc.encode(im) for im in imgs))

    try:
        results = asyncio.run(go())
    finally:
        enc.stop()
    assert [float(r[0][0]) for r in results] == [float(i) for i in range(20)]  # each gets its own answer
    assert sum(model.batches) == 20 and max(model.batches) == 8 and len(model.batches) <= 4
    assert sizes == model.batches
    assert model.thread == "cctnet-encoder"


def test_encoder_passes_errors_to_every_waiter():
    enc = BatchEncoder(_FakeModel(fail=True), max_batch=4, max_wait_s=0.01)
    enc.start()

    async def go():
        return await asyncio.gather(*(enc.encode(np.zeros((2, 3))) for _ in range(3)), return_exceptions=True)

    try:
        out = asyncio.run(go())
    finally:
        enc.stop()
    assert all(isinstance(e, RuntimeError) for e in out)


def test_encoder_not_started_refuses():
    enc = BatchEncoder(_FakeModel(), 2, 0.0)
    with pytest.raises(RuntimeError):
        asyncio.run(enc.encode(np.zeros((2, 2))))


# ----------------------------------------------------------------------------------------------- settings
def test_settings_from_env_and_auth_only_off_on_loopback(monkeypatch):
    monkeypatch.setenv("CCTNET_PORT", "9123")
    monkeypatch.setenv("CCTNET_MAX_POINTS", "77")
    s = Settings()
    assert (s.port, s.max_points) == (9123, 77)
    Settings(host="127.0.0.1", auth_enabled=False).check()
    Settings(host="::1", auth_enabled=False).check()
    Settings(host="localhost", auth_enabled=False).check()
    Settings(host="0.0.0.0", auth_enabled=True).check()
    for host in ("0.0.0.0", "10.1.2.3", "myhost"):
        with pytest.raises(ValueError, match="loopback"):
            Settings(host=host, auth_enabled=False).check()


def test_store_migrates_a_maps_table_without_store_column_features(tmp_path):
    import sqlite3

    path = tmp_path / "old.sqlite3"
    db = sqlite3.connect(path)
    db.execute("CREATE TABLE maps (id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL UNIQUE, "
               "geometry TEXT NOT NULL, index_kind TEXT NOT NULL, description TEXT NOT NULL, "
               "keep_range_images INTEGER NOT NULL, created_at REAL NOT NULL, model_checksum TEXT NOT NULL)")
    db.execute("INSERT INTO maps VALUES (1, 'old', '{}', 'flat', '', 1, 0.0, 'm0')")
    db.commit()
    db.close()
    store = SqliteMapStore(path)
    old = store.get_map("old")
    assert old.store_column_features is True and old.model_checksum == "m0"
    new = store.create_map("new", {}, "flat", "", True, "m1", store_column_features=False)
    assert new.store_column_features is False
    store.close()


def test_index_ring_key_neighbours_nearest_first_under_every_filter():
    from dataclasses import replace

    rng = np.random.default_rng(4)
    vecs = _unit(rng, 6)
    keys = [np.array([float(i), 0.0], dtype=np.float32) for i in range(6)]
    entries = [replace(e, ring_key=None if i == 1 else keys[i]) for i, e in enumerate(_entries(vecs))]
    index = MapIndex(8)
    index.add(entries[:1])  # rows are added in two batches, the first without keys known yet
    index.add([replace(entries[0], keyframe_id=999, ring_key=None)])
    index.add(entries[1:])
    query_key = np.array([0.2, 0.0], dtype=np.float32)
    got = index.ring_key_neighbours(query_key, vecs[3], 3, skip=set())
    assert [kid for kid, _ in got] == [100, 102, 103]  # 101 and 999 have no key
    assert got[2][1] == pytest.approx(1.0, abs=1e-6)  # Eq. 11 similarity of the query's own descriptor
    assert [kid for kid, _ in index.ring_key_neighbours(query_key, vecs[3], 2, skip={100})] == [102, 103]
    mask = lambda: index.excluded_positions(None, None, None, None, [102], None, None)  # noqa: E731
    assert [kid for kid, _ in index.ring_key_neighbours(query_key, vecs[3], 2, set(), mask)] == [100, 103]
    sims = dict(index.ring_key_neighbours(query_key, vecs[3], 6, set()))
    cut = sorted(sims.values())[2]
    kept = index.ring_key_neighbours(query_key, vecs[3], 6, set(), None, min_similarity=cut)
    assert {kid for kid, _ in kept} == {kid for kid, s in sims.items() if s >= cut}
    assert index.remove([100]) == 1  # the keys stay aligned with the rows
    assert [kid for kid, _ in index.ring_key_neighbours(query_key, vecs[3], 2, set())] == [102, 103]
    assert index.ring_key_neighbours(query_key, vecs[3], 0, set()) == []
    assert MapIndex(8).ring_key_neighbours(query_key, vecs[3], 3, set()) == []


def test_index_ring_keys_of_follows_the_rows_through_adds_removes_and_rebuilds():
    from dataclasses import replace

    rng = np.random.default_rng(5)
    vecs = _unit(rng, 4)
    keys = [np.array([float(i), 1.0], dtype=np.float32) for i in range(4)]
    entries = [replace(e, ring_key=None if i == 1 else keys[i]) for i, e in enumerate(_entries(vecs))]
    index = MapIndex(8)
    assert index.ring_keys_of([100]) is None  # no key known at all
    index.add(entries[:2])
    index.add(entries[1:])  # 101 again: skipped, not indexed twice
    assert len(index) == 4
    got = index.ring_keys_of([103, 101, 100, 555])
    np.testing.assert_array_equal(got[[0, 2]], [keys[3], keys[0]])
    assert np.isnan(got[1]).all() and np.isnan(got[3]).all()  # no key; not indexed
    index.remove([100, 102])
    np.testing.assert_array_equal(index.ring_keys_of([103]), [keys[3]])  # rows moved, the key followed
    assert np.isnan(index.ring_keys_of([100])).all()
    index.replace_all(entries[1:])  # a rebuild from a store read that predates the delete of 102
    assert len(index) == 2  # 101 and 103: a deleted keyframe stays deleted
    got = index.ring_keys_of([101, 102, 103])
    np.testing.assert_array_equal(got[2], keys[3])
    assert np.isnan(got[0]).all() and np.isnan(got[1]).all()  # no key; deleted
    assert index.add(entries[2:3]) == 0 and len(index) == 2  # nor does an add bring it back


def test_candidate_ring_keys_come_from_the_index_and_missing_ones_from_the_image():
    from dataclasses import replace

    from model.range_image import PRESETS, project
    from model.recognition.candidates import ring_keys_of
    from model.recognition.rescoring import Rescorer
    from service.search import StoreSource
    from tests.scenes import scene_points

    spec = PRESETS["VLP-16"]
    images = [project(scene_points(spec, seed=s), spec).range for s in range(3)]
    true_keys = ring_keys_of(np.stack(images), spec)
    rng = np.random.default_rng(6)
    entries = _entries(_unit(rng, 3))
    index = MapIndex(8)

    def candidate_ring_keys(index, ids, images, spec):
        by_id = dict(zip(ids, images, strict=False))  # the rescorer reads a candidate's image on demand
        return Rescorer._ring_keys(StoreSource(None, index), ids, lambda wanted: [by_id[k] for k in wanted],
                                   spec)

    np.testing.assert_allclose(candidate_ring_keys(index, [100, 101], images[:2], spec), true_keys[:2])
    stored = np.full_like(true_keys[0], 7.0)  # what the index holds wins over the image
    index.add([replace(entries[0], ring_key=stored), entries[1], replace(entries[2], ring_key=true_keys[2])])
    got = candidate_ring_keys(index, [100, 101, 102], images, spec)
    np.testing.assert_array_equal(got[0], stored)
    np.testing.assert_allclose(got[1:], true_keys[1:], rtol=1e-6)


def test_store_adds_the_ring_key_column_to_an_older_keyframes_table(tmp_path):
    import sqlite3

    path = tmp_path / "old.sqlite3"
    store = SqliteMapStore(path)
    m = store.create_map("m", {}, "flat", "", True, "m0")
    store.close()
    db = sqlite3.connect(path)  # an older build's table: no ring_key column
    db.execute("ALTER TABLE keyframes DROP COLUMN ring_key")
    db.commit()
    db.close()
    store = SqliteMapStore(path)
    frame = NewKeyframe(pose=np.eye(4), timestamp=0.0, robot_id="r", session_id="s", tags=[], metadata={},
                        descriptor=np.ones(4, dtype=np.float32), column_features=b"", range_image=None,
                        model_checksum="m0")
    (kf,) = store.add_keyframes(m.id, [frame])
    assert kf.ring_key is None
    store.set_ring_keys({kf.id: np.array([1.5, 2.5], dtype=np.float32), 12345: np.zeros(2)})
    store.close()
    assert SqliteMapStore(path).get_keyframe(m.id, kf.id).ring_key.tolist() == [1.5, 2.5]


def test_nearest_first_hands_the_top_to_the_nearest_agreeing_keyframe_by_the_indexed_poses():
    from model.recognition.interfaces import Match
    from model.recognition.places import NearestPlacement
    from service.search import StoreSource

    def Aligned(kid, yaw, score, bev_score=None, offset=None, bev_yaw=None):  # noqa: N802
        return Match(kid, 0.0, score, yaw, score, bev_score, offset, bev_yaw)

    def nearest_first(index, aligned, tolerance, heading=None):
        return NearestPlacement(tolerance, heading)(StoreSource(None, index), aligned)

    def turned(deg: float) -> np.ndarray:
        a = np.radians(deg)
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    index = MapIndex(8)
    vecs = _unit(np.random.default_rng(0), 4)
    # the query stands at (10, 0) on the map. Keyframe 1 (the best) at (20, 0), turned by 90 deg: the query
    # is 10 m behind its right side, at (0, 10) in its frame. Keyframe 2 at (11, 0), unturned: the query at
    # (-1, 0). Keyframe 3 at (10.5, 0) places the query 30 m off (another pass). Keyframe 4 is deleted.
    poses = [((20.0, 0.0), 90.0), ((11.0, 0.0), 0.0), ((10.5, 0.0), 0.0), ((12.0, 0.0), 0.0)]
    index.add([Entry(i + 1, vecs[i], np.array([*xy, 0.0]), float(i), "s", None, turned(deg))
               for i, (xy, deg) in enumerate(poses)])
    got = index.planar_poses_of([1, 99])
    np.testing.assert_allclose(got[0][:2, :2], turned(90.0))
    np.testing.assert_allclose(got[0][:3, 3], (20.0, 0.0, 0.0))
    assert np.isnan(got[1]).all()
    index.remove([4])
    aligned = [Aligned(1, 0.0, 0.9, 0.8, (0.0, 10.0)), Aligned(4, 0.0, 0.85, 0.8, (-2.0, 0.0)),
               Aligned(3, 0.0, 0.8, 0.7, (30.0, 0.0)), Aligned(2, 0.0, 0.7, 0.6, (-1.0, 0.0))]
    assert [a.keyframe_id for a in nearest_first(index, aligned, 8.0)] == [2, 4, 3, 1]
    assert nearest_first(index, aligned, 0.0) == aligned  # off
    no_bev = [Aligned(a.keyframe_id, a.yaw_deg, a.score) for a in aligned]
    assert nearest_first(index, no_bev, 8.0) == no_bev  # the BEV term was not computed
    # with a heading tolerance: keyframe 1 (turned 90 deg) sees the query turned by 90 deg (heading 0), and
    # keyframe 2 by 0 (heading 0) or by 60 deg (heading -60: it turns the query another way)
    def with_yaws(yaws: dict[int, float]) -> list[Aligned]:
        return [Aligned(a.keyframe_id, a.yaw_deg, a.score, a.bev_score, a.bev_offset_m,
                        yaws.get(a.keyframe_id, 0.0)) for a in aligned]

    alike = with_yaws({1: 90.0, 2: 0.0})
    assert [a.keyframe_id for a in nearest_first(index, alike, 8.0, 20.0)] == [2, 4, 3, 1]
    turned_away = with_yaws({1: 90.0, 2: 60.0})
    assert nearest_first(index, turned_away, 8.0, 20.0) == turned_away
    assert [a.keyframe_id for a in nearest_first(index, turned_away, 8.0, 90.0)] == [2, 4, 3, 1]
    assert nearest_first(index, turned_away, 8.0, 180.0) == nearest_first(index, turned_away, 8.0)  # any turn


def test_nearest_settings_are_bounded_and_read_from_the_environment(monkeypatch):
    from service.config import Settings

    monkeypatch.setenv("CCTNET_RERANK_NEAREST_TOLERANCE_M", "4")
    monkeypatch.setenv("CCTNET_RERANK_NEAREST_HEADING_TOLERANCE_DEG", "180")
    settings = Settings()
    got = (settings.rerank_nearest_tolerance_m, settings.rerank_nearest_heading_tolerance_deg)
    assert got == (4.0, 180.0)
    for bad in ({"rerank_nearest_tolerance_m": -1.0}, {"rerank_nearest_heading_tolerance_deg": 181.0},
                {"rerank_nearest_tolerance_m": float("nan")}):
        with pytest.raises(ValueError):
            Settings(**bad)
