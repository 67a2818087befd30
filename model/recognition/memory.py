"""The recogniser's two interfaces over arrays in memory: what ``cctnet eval`` and the tests drive it with.

``MemoryIndex`` answers like the service's FAISS index (service/index.py) over a chosen database of frames:
Eq. 11 similarity clipped to [0, 1], ties in the database's order, the ring-key neighbours by the same
rule. ``MemorySource`` serves frames as the service's store holds them: range images rounded to whole
centimetres (``as_stored``, the store's codec), ring keys computed from those, BEV grids built once and kept.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from model.range_image import LidarSpec

CM_PER_M = 100.0
MAX_CM = 65534  # the store's codec keeps ranges as uint16 centimetres (service/codec.py)


def as_stored(image: np.ndarray) -> np.ndarray:
    """A range image as the service's store gives it back: 1 cm steps up to 655.34 m, empty pixels -1."""
    image = np.asarray(image, dtype=np.float32)
    cm = np.where(image > 0, np.clip(np.rint(image * CM_PER_M), 1, MAX_CM), 0).astype(np.uint16)
    return np.where(cm > 0, cm.astype(np.float32) / CM_PER_M, np.float32(-1.0)).astype(np.float32)


def similarity_of(inner_products: np.ndarray) -> np.ndarray:
    """Eq. 11 of float32 inner products of unit descriptors, clipped to [0, 1] as the service's index."""
    return np.clip((np.asarray(inner_products, dtype=np.float32).astype(np.float64) + 1.0) / 2.0, 0.0, 1.0)


class MemoryIndex:
    """Search over the rows ``database`` (frame ids, in insertion order) of ``descriptors`` [N, D] and
    ``ring_keys`` [N, rings] (or None). No filters but the database itself and ``min_similarity``."""

    def __init__(self, descriptors: np.ndarray, database: np.ndarray, ring_keys: np.ndarray | None = None,
                 min_similarity: float = 0.0) -> None:
        self.database = np.asarray(database, dtype=np.int64)
        self.vectors = np.asarray(descriptors, dtype=np.float32)[self.database]
        self.ring_keys = None if ring_keys is None else np.asarray(ring_keys, dtype=np.float32)[self.database]
        self.min_similarity = min_similarity

    def search(self, descriptor: np.ndarray, k: int) -> list[tuple[int, float]]:
        if k <= 0 or len(self.database) == 0:
            return []
        ip = self.vectors @ np.asarray(descriptor, dtype=np.float32)
        raw = (ip.astype(np.float64) + 1.0) / 2.0
        want = min(k, len(raw))
        rows = np.argpartition(-ip, want - 1)[:want] if want < len(raw) else np.arange(len(raw))
        rows = rows[np.lexsort((rows, -ip[rows]))]
        rows = rows[raw[rows] >= self.min_similarity]
        return [(int(self.database[r]), float(min(1.0, max(0.0, raw[r])))) for r in rows]

    def ring_key_neighbours(self, query_key: np.ndarray, descriptor: np.ndarray, count: int,
                            skip: set[int]) -> list[tuple[int, float]]:
        # the rule of service.index.MapIndex.ring_key_neighbours
        if count <= 0 or self.ring_keys is None or len(self.database) == 0:
            return []
        q = np.asarray(descriptor, dtype=np.float32).reshape(-1)
        distance = np.linalg.norm(self.ring_keys - np.asarray(query_key, dtype=np.float32)[None], axis=1)
        usable = np.isfinite(distance)
        if self.min_similarity > 0:
            usable &= similarity_of(self.vectors @ q) >= self.min_similarity
        rows = np.nonzero(usable)[0]
        want = min(len(rows), count + len(skip))
        if want < len(rows):
            rows = rows[np.argpartition(distance[rows], want - 1)[:want]]
        nearest = rows[np.argsort(distance[rows], kind="stable")]
        chosen = [row for row in nearest if int(self.database[row]) not in skip][:count]
        similarity = similarity_of(self.vectors[chosen] @ q) if chosen else np.zeros(0)
        return [(int(self.database[row]), float(sim)) for row, sim in zip(chosen, similarity, strict=True)]


class MemorySource:
    """Frames by id (their index in ``ranges``): range images as stored, poses [N, 4, 4], ring keys
    computed from the stored images (``ring_keys`` may give them), BEV grids built once and kept, column
    features from ``features_of(ids) -> [len(ids), C, W]`` when given."""

    def __init__(self, ranges: np.ndarray, poses: np.ndarray, spec: LidarSpec,
                 ring_keys: np.ndarray | None = None,
                 features_of: Callable[[list[int]], np.ndarray] | None = None,
                 stored: Callable[[np.ndarray], np.ndarray] = as_stored) -> None:
        self.ranges = ranges
        self.poses = np.asarray(poses, dtype=np.float64)
        self.spec = spec
        self.stored = stored
        self.features_of = features_of
        self._images: dict[int, np.ndarray] = {}
        self._grids: dict[tuple[object, int], np.ndarray] = {}  # (BevConfig, frame id) -> grid
        # ((shape, row pool, column pool), frame id) -> pooled image (model.rerank.alignment_input) or None
        self._pooled: dict[tuple[object, int], np.ndarray | None] = {}
        # (RecognizerConfig, frame id) -> prepared clouds (model/recognition/verification.py)
        self.verification_clouds: dict[tuple[object, int], object] = {}
        self.keys = ring_keys

    def image(self, kid: int) -> np.ndarray:
        if kid not in self._images:
            self._images[kid] = self.stored(np.asarray(self.ranges[kid], dtype=np.float32))
        return self._images[kid]

    def all_ring_keys(self, batch: int = 64) -> np.ndarray:
        """Every frame's ring key, of the stored images (computed once)."""
        if self.keys is None:
            from model.recognition.candidates import ring_keys_of

            n = len(self.ranges)
            self.keys = np.concatenate([
                ring_keys_of(np.stack([self.stored(np.asarray(self.ranges[i], dtype=np.float32))
                                       for i in range(lo, min(n, lo + batch))]), self.spec)
                for lo in range(0, n, batch)]) if n else np.zeros((0, 0), dtype=np.float32)
        return self.keys

    def range_images(self, ids: list[int]) -> dict[int, np.ndarray | None]:
        return {kid: self.image(kid) for kid in ids}

    def column_features(self, ids: list[int]) -> dict[int, np.ndarray]:
        if self.features_of is None:
            raise ValueError("this source has no column features (features_of)")
        return dict(zip(ids, self.features_of(ids), strict=True)) if ids else {}

    def ring_keys(self, ids: list[int]) -> np.ndarray | None:
        return self.all_ring_keys()[np.asarray(ids, dtype=np.int64)].copy()

    def planar_poses(self, ids: list[int]) -> np.ndarray:
        poses = self.poses[np.asarray(ids, dtype=np.int64)].copy()
        poses[:, 2, :3] = [0.0, 0.0, 1.0]
        poses[:, :2, 2] = 0.0
        poses[:, 3] = [0.0, 0.0, 0.0, 1.0]
        return poses

    def alignment_inputs(self, ids: list[int], shape: tuple[int, int], row_pool: int,
                         column_pool: int) -> dict[int, np.ndarray | None]:
        """Pooled once per frame and kept (the frames never change); read through ``range_images``."""
        from model.rerank import alignment_input

        key = (tuple(shape), row_pool, column_pool)
        missing = [kid for kid in ids if (key, kid) not in self._pooled]
        if missing:
            images = self.range_images(missing)
            for kid, img in images.items():
                ok = img is not None and img.shape == tuple(shape)
                self._pooled[key, kid] = alignment_input(img, row_pool, column_pool) if ok else None
        return {kid: self._pooled[key, kid] for kid in ids if (key, kid) in self._pooled}

    def bev_grids(self, ids: list[int], images_of: Callable[[list[int]], list[np.ndarray]], spec: LidarSpec,
                  config) -> np.ndarray:  # noqa: ANN001
        from model.recognition.rescoring import bev_grid

        missing = [kid for kid in ids if (config, kid) not in self._grids]
        if missing:
            for kid, image in zip(missing, images_of(missing), strict=True):
                self._grids[config, kid] = bev_grid(image, spec, config)
        return np.stack([self._grids[config, kid] for kid in ids])
