"""The recogniser (model/recognition): profiles and settings, the in-memory index against the service's,
and each stage's order against the model.rerank / model.bev functions it composes."""

from __future__ import annotations

import numpy as np
import pytest

from model.range_image import PRESETS, project
from model.recognition import PROFILES, Query, Recognizer, RecognizerConfig, profile_config
from model.recognition.memory import MemoryIndex, MemorySource, as_stored
from tests.scenes import rotate_z, scene_points

SPEC = PRESETS["VLP-16"]


def _unit(rng: np.random.Generator, n: int, dim: int = 8) -> np.ndarray:
    v = rng.normal(size=(n, dim)).astype(np.float32)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_the_default_profile_is_the_services_defaults_and_settings_override_a_profile(monkeypatch) -> None:
    from service.config import RECOGNIZER_FIELDS, Settings

    assert PROFILES["default"] == RecognizerConfig() == Settings().recognizer_config()
    settings = Settings()
    for name, field in RECOGNIZER_FIELDS.items():  # every mapped setting shows the default profile's value
        assert getattr(settings, name) == getattr(PROFILES["default"], field), name
    monkeypatch.setenv("CCTNET_RECOGNIZER_PROFILE", "thorough")
    monkeypatch.setenv("CCTNET_RERANK_CANDIDATES", "5")
    config = Settings().recognizer_config()
    assert (config.candidates, config.ring_key_candidates) == (5, PROFILES["thorough"].ring_key_candidates)
    monkeypatch.setenv("CCTNET_RECOGNIZER_PROFILE", "fast")
    assert Settings().recognizer_config().reranks is False
    monkeypatch.setenv("CCTNET_RECOGNIZER_PROFILE", "slow")
    with pytest.raises(ValueError, match="unknown recogniser profile"):
        Settings()
    with pytest.raises(ValueError, match="unknown recogniser field"):
        profile_config("default", {"candidate": 3})
    with pytest.raises(ValueError):
        profile_config("default", {"lateral_offsets_m": [1.0]})


def test_memory_index_answers_as_the_services_index() -> None:
    from service.index import Entry, MapIndex

    rng = np.random.default_rng(4)
    vectors, keys = _unit(rng, 40), rng.uniform(0, 3, (40, 5)).astype(np.float32)
    index = MapIndex(8)
    index.add([Entry(100 + i, vectors[i], np.zeros(3), float(i), "s", keys[i]) for i in range(40)])
    memory = MemoryIndex(vectors, np.arange(40), keys)
    query, key = _unit(rng, 1)[0], rng.uniform(0, 3, 5)
    for k in (1, 7, 40, 60):
        want = index.search(query, k)
        got = memory.search(query, k)
        assert [kid - 100 for kid, _ in want] == [kid for kid, _ in got]
        np.testing.assert_allclose([s for _, s in got], [s for _, s in want], rtol=0, atol=1e-6)
    for count, skip in ((3, set()), (5, {2, 7, 11}), (50, {0})):
        want = index.ring_key_neighbours(key, query, count, {100 + s for s in skip})
        got = memory.ring_key_neighbours(key, query, count, skip)
        assert [kid - 100 for kid, _ in want] == [kid for kid, _ in got]
    assert memory.search(query, 0) == [] and MemoryIndex(vectors, np.arange(0)).search(query, 3) == []


def test_the_store_keeps_what_the_memory_source_serves() -> None:
    from service import codec

    image = project(scene_points(SPEC, seed=1), SPEC).range
    np.testing.assert_array_equal(as_stored(image), codec.decode_range_image(codec.encode_range_image(image)))


def _scene(n: int = 7):
    """Frames of five places (two revisited 1 m off), 60 m apart, and the query: place 2 turned by 30 deg."""
    places = [0, 1, 2, 3, 4, 2, 1]
    frames = [rotate_z(scene_points(SPEC, seed=p), 15.0 * i) for i, p in enumerate(places[:n])]
    images = np.stack([project(f, SPEC).range for f in frames]).astype(np.float32)
    poses = np.stack([np.eye(4)] * n)
    poses[:, 0, 3] = [60.0 * p + (1.0 if i >= 5 else 0.0) for i, p in enumerate(places[:n])]
    query_image = project(rotate_z(scene_points(SPEC, seed=2), 30.0), SPEC).range.astype(np.float32)
    return images, poses, query_image


def _rescoring_setup():
    """The scene's map as a MemorySource and MemoryIndex, a query descriptor, and a config that re-scores
    every frame with no placement or distinct-place reordering (so the fused score alone orders them)."""
    images, poses, query_image = _scene()
    rng = np.random.default_rng(0)
    descriptors = _unit(rng, len(images))
    q = _unit(rng, 1)[0]
    config = RecognizerConfig(candidates=len(images), ring_key_candidates=0, min_separation_m=0.0,
                              nearest_tolerance_m=0.0, candidate_separation_m=0.0, bev_radius_m=30.0,
                              bev_max_shift_m=10.0)
    source = MemorySource(images, poses, SPEC)
    index = MemoryIndex(descriptors, np.arange(len(images)), source.all_ring_keys())
    return images, query_image, q, config, source, index


def test_rescoring_orders_by_the_fused_terms_of_model_rerank_and_model_bev() -> None:
    from model.baselines.scan_context import ScanContext
    from model.bev import raised_points, register
    from model.recognition.rescoring import bev_grid
    from model.rerank import align_lateral, fused_score, penalised, with_bev, with_descriptor, with_verified
    from model.verify import verified_overlaps

    images, query_image, q, config, source, index = _rescoring_setup()
    found = Recognizer(config).recognize(Query(query_image, q, SPEC), len(images), index, source, yaw=False)
    assert found.ranking == "range_alignment"
    stored = np.stack([as_stored(img) for img in images])
    similarity = dict(index.search(q, len(images)))
    sims = np.array([similarity[i] for i in range(len(images))])
    yaws, peaks, offsets = align_lateral(query_image, stored, SPEC, config.lateral_offsets_m,
                                         config.lateral_penalty_per_m)
    keys = ScanContext(SPEC).ring_keys(stored).astype(np.float32)  # held as float32, as the store does
    query_key = ScanContext(SPEC).ring_keys(query_image[None])[0]
    bev = config.bev_config()
    grids = np.stack([bev_grid(s, SPEC, bev) for s in stored])
    match = register(raised_points(query_image, SPEC), grids, bev)
    fused = with_bev(with_descriptor(fused_score(penalised(peaks, offsets, config.lateral_penalty_per_m),
                                                 np.linalg.norm(keys - query_key, axis=1)), sims, 2.0),
                     match.score, 100.0)
    order = np.argsort(-fused, kind="stable")
    assert [m.keyframe_id for m in found.matches] == order.tolist()
    np.testing.assert_allclose([m.score for m in found.matches], fused[order], rtol=1e-12)
    assert found.confidence == pytest.approx(fused.max(), rel=1e-12)
    assert found.matches[0].keyframe_id in (2, 5)  # the query's place
    # the verified overlap adds its weighted term to each candidate and to nothing else
    verified = Recognizer(config.model_copy(update={"verify_weight": 4.0})).recognize(
        Query(query_image, q, SPEC), len(images), index, source, yaw=False)
    want = with_verified(fused, verified_overlaps(query_image, stored, match, SPEC), 4.0)
    got = {m.keyframe_id: m.score for m in verified.matches}
    np.testing.assert_allclose([got[i] for i in range(len(images))], want, rtol=1e-12)


def test_bev_candidates_registers_only_the_best_by_the_score_before_bev() -> None:
    """With bev_candidates = 3 of 7, exactly the 3 best by the pre-BEV score are registered (the same BEV
    score, yaw and offset as when all are), the rest get BEV score 0 and no offset; 0 and 7 give the
    unpruned answer."""
    images, query_image, q, base, source, index = _rescoring_setup()

    def hits(**update):
        found = Recognizer(base.model_copy(update=update)).recognize(Query(query_image, q, SPEC), len(images),
                                                                     index, source, yaw=False)
        return {m.keyframe_id: m for m in found.matches}, [m.keyframe_id for m in found.matches]

    def fields(found):
        by_id, order = found
        return order, [(m.score, m.bev_score, m.bev_offset_m, m.bev_yaw_deg) for m in by_id.values()]

    every, every_order = hits()
    assert fields(hits(bev_candidates=len(images))) == fields((every, every_order))
    no_bev, _ = hits(bev_weight=0.0)
    pre_bev = sorted(no_bev, key=lambda kid: -no_bev[kid].score)[:3]  # the score before BEV, best first
    pruned, order = hits(bev_candidates=3)
    assert {kid for kid, m in pruned.items() if m.bev_offset_m is not None} == set(pre_bev)
    for kid, m in pruned.items():
        if kid in pre_bev:
            want = every[kid]
            assert (m.bev_score, m.bev_offset_m, m.bev_yaw_deg) == (want.bev_score, want.bev_offset_m,
                                                                    want.bev_yaw_deg)
            assert m.score == pytest.approx(every[kid].score, rel=1e-12)
        else:
            assert m.bev_score == 0.0 and m.bev_yaw_deg is None
            assert m.score == pytest.approx(no_bev[kid].score, rel=1e-12)
    assert order == sorted(pruned, key=lambda kid: (-pruned[kid].score, order.index(kid)))
    with pytest.raises(ValueError, match="bev_candidates"):
        RecognizerConfig(verify_weight=1.0, bev_candidates=3)


def test_candidates_places_and_the_descriptor_order() -> None:
    from model.rerank import distinct_places

    images, poses, query_image = _scene()
    rng = np.random.default_rng(1)
    descriptors = _unit(rng, len(images))
    q = descriptors[3] * 0.9 + descriptors[1] * 0.1
    q /= np.linalg.norm(q)
    source = MemorySource(images, poses, SPEC, features_of=lambda ids: np.ones((len(ids), 2, SPEC.width)))
    index = MemoryIndex(descriptors, np.arange(len(images)), source.all_ring_keys())
    by_descriptor = [kid for kid, _ in index.search(q, len(images))]
    # re-scoring sees only the descriptor's best max(k, candidates) (no ring-key ones)
    two = Recognizer(RecognizerConfig(candidates=2, ring_key_candidates=0, candidate_separation_m=0.0))
    for k in (1, 2, 4):
        found = two.recognize(Query(query_image, q, SPEC), k, index, source, yaw=False)
        assert {m.keyframe_id for m in found.matches} <= set(by_descriptor[:max(k, 2)])
        assert len(found.matches) == k
    # the fast profile: the descriptor's order as distinct places 50 m apart, the yaw from column features
    fast = Recognizer(PROFILES["fast"]).recognize(Query(query_image, q, SPEC, np.ones((2, SPEC.width))), 7,
                                                  index, source)
    assert fast.ranking == "descriptor"
    want = [by_descriptor[i] for i in distinct_places(poses[by_descriptor, :3, 3], 50.0)]
    assert [m.keyframe_id for m in fast.matches] == want
    assert all(np.isfinite(m.yaw_deg) for m in fast.matches)
    # a request's rerank=False is the fast profile's order; a candidate without a stored image falls back
    default = Recognizer()
    off = default.recognize(Query(query_image, q, SPEC), 7, index, source, rerank=False, yaw=False)
    assert [m.keyframe_id for m in off.matches] == want

    class NoImage(MemorySource):
        def range_images(self, ids):
            return {kid: None if kid == ids[-1] else self.image(kid) for kid in ids}

    hollow = NoImage(images, poses, SPEC)
    back = default.recognize(Query(query_image, q, SPEC), 7, index, hollow, yaw=False)
    assert back.ranking == "descriptor" and [m.keyframe_id for m in back.matches] == want

    class Vanishing(MemorySource):  # the candidates are deleted after their pooled images were read
        def __init__(self, *args) -> None:
            super().__init__(*args)
            self.reads = 0

        def range_images(self, ids):
            self.reads += 1
            return super().range_images(ids) if self.reads == 1 else {}

    gone = Vanishing(images, poses, SPEC)
    late = default.recognize(Query(query_image, q, SPEC), 7, index, gone, yaw=False)
    assert gone.reads == 3  # the pooled inputs, then the BEV grids' images (gone), then the verification's
    assert late.ranking == "descriptor" and [m.keyframe_id for m in late.matches] == want
    assert all(m.verification is None for m in late.matches)
