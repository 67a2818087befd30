"""The service's place search: the recogniser (model/recognition) over one map's FAISS index and store.

``MapIndexAdapter`` binds one query's filters to the map's index; ``StoreSource`` reads keyframes from the
store (range images and column features decoded, features missing from the store recomputed by the
encoder) and poses, ring keys, BEV grids and pooled range images from the index (the grids in its
``bev_grids`` cache, service/bev_cache.py; the pooled images in its ``alignment_inputs`` cache,
service/alignment_cache.py). ``search`` runs the recogniser in a worker thread and turns its matches into
hits.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from starlette.concurrency import run_in_threadpool

from model.bev import BevConfig
from model.range_image import LidarSpec
from model.recognition import Query, Recognizer, RecognizerConfig
from model.recognition.interfaces import Verification
from model.recognition.rescoring import bev_grid
from service import codec
from service.errors import ApiError
from service.index import MapIndex
from service.maps import get_index, image_spec, spec_of
from service.schemas import Hit, PoseOut, QueryFilters, Ranking, RelativePose
from service.state import ServiceState
from service.store.base import KeyframeRecord, MapRecord

# Stages of a re-scored query (Recognition.stages_ms) timed as the request's ``search_ms``; the rest are its
# ``rerank_ms``. A query answered in the descriptor's order has no ``rerank_ms``.
SEARCH_STAGES = ("candidates",)


@dataclass
class SearchResult:
    hits: list[Hit]
    ranking: Ranking


@lru_cache(maxsize=8)
def recognizer_for(config: RecognizerConfig) -> Recognizer:
    """One recogniser per config (they hold no per-query state)."""
    return Recognizer(config)


class MapIndexAdapter:
    """``model.recognition.DescriptorIndex`` over a ``MapIndex`` with one query's filters.

    ``excluded`` runs under the lock of each index call: keyframes can be added between the descriptor
    search and the ring-key search, so each builds the mask for the rows the index then has."""

    def __init__(self, index: MapIndex, excluded: Callable[[], np.ndarray], min_similarity: float) -> None:
        self.index = index
        self.excluded = excluded
        self.min_similarity = min_similarity

    def search(self, descriptor: np.ndarray, k: int) -> list[tuple[int, float]]:
        return self.index.search(descriptor, k, self.excluded, self.min_similarity)

    def ring_key_neighbours(self, query_key: np.ndarray, descriptor: np.ndarray, count: int,
                            skip: set[int]) -> list[tuple[int, float]]:
        return self.index.ring_key_neighbours(query_key, descriptor, count, skip, self.excluded,
                                              self.min_similarity)


class StoreSource:
    """``model.recognition.KeyframeSource`` over the service's store and one map's index. Called from a
    worker thread of the request (``search``), where the async encoder is reached through anyio."""

    def __init__(self, state: ServiceState, index: MapIndex) -> None:
        self.state = state
        self.index = index

    def range_images(self, ids: list[int]) -> dict[int, np.ndarray | None]:
        blobs = self.state.store.get_range_images(ids)
        return {kid: None if blob is None else codec.decode_range_image(blob) for kid, blob in blobs.items()}

    def column_features(self, ids: list[int]) -> dict[int, np.ndarray]:
        """Stored features decoded, the others recomputed from the range images (one forward pass)."""
        from anyio import from_thread

        blobs = self.state.store.get_column_features(ids)
        out = {kid: codec.decode_features(b) for kid, b in blobs.items() if b}
        missing = [kid for kid in ids if kid in blobs and not blobs[kid]]
        if missing:
            images = self.state.store.get_range_images(missing)
            have = [kid for kid in missing if images.get(kid) is not None]
            if have:
                results = from_thread.run(self.state.encoder.encode_many,
                                          [codec.decode_range_image(images[kid]) for kid in have])
                out.update({kid: feat for kid, (_, feat) in zip(have, results, strict=True)})
        return out

    def ring_keys(self, ids: list[int]) -> np.ndarray | None:
        return self.index.ring_keys_of(ids)

    @property
    def verification_clouds(self):  # noqa: ANN201 - service.verification_cache.VerificationCloudCache
        """The map's held registration clouds (model/recognition/verification.py uses them)."""
        return self.index.verification_clouds

    def planar_poses(self, ids: list[int]) -> np.ndarray:
        return self.index.planar_poses_of(ids)

    def alignment_inputs(self, ids: list[int], shape: tuple[int, int], row_pool: int,
                         column_pool: int) -> dict[int, np.ndarray | None]:
        """Held in the index's ``alignment_inputs`` cache (service/alignment_cache.py); the others read from
        the store, decoded, pooled and held."""
        from model.rerank import alignment_input

        cache = self.index.alignment_inputs
        if (row_pool, column_pool) != (cache.row_pool, cache.column_pool):
            raise ValueError(f"alignment inputs pooled {row_pool} x {column_pool} asked of a cache of "
                             f"{cache.row_pool} x {cache.column_pool}")
        held = cache.get_many(ids)
        missing = [kid for kid in ids if kid not in held]
        read = self.range_images(missing) if missing else {}
        built = {kid: (img.shape, alignment_input(img, row_pool, column_pool))
                 for kid, img in read.items() if img is not None}
        cache.put_many(built)
        out: dict[int, np.ndarray | None] = {}
        for kid in ids:
            entry = held.get(kid) or built.get(kid)
            if entry is not None:
                out[kid] = entry[1] if tuple(entry[0]) == tuple(shape) else None
            elif kid in read:
                out[kid] = None  # kept without a range image
        return out

    def bev_grids(self, ids: list[int], images_of: Callable[[list[int]], list[np.ndarray]], spec: LidarSpec,
                  config: BevConfig) -> np.ndarray:
        cache = self.index.bev_grids
        if config.cells != cache.cells:
            raise ValueError(f"BEV grids of side {config.cells} asked of a cache of side {cache.cells}")
        held = cache.get_many(ids)
        missing = [kid for kid in ids if kid not in held]
        built = {kid: bev_grid(image, spec, config)
                 for kid, image in zip(missing, images_of(missing) if missing else [], strict=True)}
        cache.put_many(built)
        return np.stack([held[kid] if kid in held else built[kid] for kid in ids])


def relative_pose_of(verification: Verification | None) -> RelativePose | None:
    """The response's shape of a hit's verification (None when it was not verified)."""
    if verification is None:
        return None
    rmse = verification.fitness_rmse_m
    return RelativePose(matrix=verification.pose.tolist(), position=list(verification.position),
                        quaternion=list(verification.quaternion_xyzw), yaw_deg=verification.yaw_deg,
                        information=verification.information.tolist(),
                        fitness_rmse_m=rmse if np.isfinite(rmse) else None,
                        verified_overlap=verification.overlap, converged=verification.converged)


def charge_rerank(clock, stages_ms: dict[str, float]) -> None:  # noqa: ANN001 - service.clock.Clock
    """Move the recogniser's re-scoring time out of the clock's ``search`` stage (just lapped, it holds the
    whole search) into its ``rerank`` stage."""
    rerank = min(stages_ms.get("rerank", 0.0), clock.stages["search"])
    clock.stages["search"] -= rerank
    clock.stages["rerank"] += rerank


def check_k(state: ServiceState, k: int) -> None:
    if k > state.settings.max_k:
        raise ApiError(422, "k_too_large", f"k={k} exceeds the limit {state.settings.max_k}")


async def search(state: ServiceState, record: MapRecord, image: np.ndarray, descriptor: np.ndarray,
                 features: np.ndarray, k: int, filters: QueryFilters, session_id: str | None,
                 timestamp: float | None, stages_ms: dict[str, float], rerank: bool = True,
                 min_separation_m: float | None = None) -> SearchResult:
    """The k best keyframes for the query after the filters (and ``min_similarity``), best first: the
    recogniser of ``settings.recognizer_config()`` (model/recognition/recognizer.py says how), re-scoring
    only where the request asks (``rerank``) and the map keeps range images. Each hit's similarity is the
    descriptor's Eq. 11 value; its yaw and yaw_score come from the re-scoring (or the column features in
    the descriptor's order). Keyframes deleted between the search and the store reads are dropped, so
    fewer than k hits can come back. ``stages_ms`` gets the ``search`` and ``rerank`` times."""
    index = get_index(state, record)
    prior = filters.pose_prior.to_matrix()[:3, 3] if filters.pose_prior is not None else None

    def excluded() -> np.ndarray:
        return index.excluded_positions(session_id, timestamp, filters.exclude_session_within_s,
                                        filters.exclude_session_last_n, filters.exclude_ids, prior,
                                        filters.radius_m)

    recognizer = recognizer_for(state.settings.recognizer_config())
    query = Query(image, descriptor, image_spec(state, spec_of(record)), features)
    found = await run_in_threadpool(
        recognizer.recognize, query, k, MapIndexAdapter(index, excluded, filters.min_similarity),
        StoreSource(state, index), rerank=rerank and record.keep_range_images,
        min_separation_m=min_separation_m, verify=record.keep_range_images)
    for stage, ms in found.stages_ms.items():
        key = "search" if stage in SEARCH_STAGES or found.ranking == "descriptor" else "rerank"
        stages_ms[key] = stages_ms.get(key, 0.0) + ms
    frames: dict[int, KeyframeRecord] = await run_in_threadpool(
        state.store.get_keyframes, record.id, [m.keyframe_id for m in found.matches])
    matches = [m for m in found.matches if not filters.accepted_only
               or (m.verification is not None and m.verification.accepted)]
    hits = [Hit(keyframe_id=m.keyframe_id, similarity=m.similarity,
                overlap_estimate=None if m.verification is None else m.verification.overlap,
                yaw_deg=m.yaw_deg, yaw_score=m.yaw_score, bev_score=m.bev_score,
                bev_offset_m=None if m.bev_offset_m is None else list(m.bev_offset_m),
                verified=m.verification is not None,
                accepted=m.verification is not None and m.verification.accepted,
                relative_pose=relative_pose_of(m.verification),
                pose=PoseOut.from_matrix(kf.pose), timestamp=kf.timestamp, robot_id=kf.robot_id,
                session_id=kf.session_id, tags=kf.tags, metadata=kf.metadata)
           for m in matches if (kf := frames.get(m.keyframe_id)) is not None]
    return SearchResult(hits, found.ranking)  # type: ignore[arg-type]
