"""Per-map FAISS index (exact flat or HNSW) over L2-normalised descriptors, with id mapping and filters.

The index is derived data: it is rebuilt from the store at start-up and kept in step with every write.
Inner product on unit vectors is the cosine, so Eq. 11 similarity is ``(ip + 1) / 2``. Next to the vectors
the index keeps what the query filters need (position, time, session, insertion order), so filtering
never touches the store. A delete rebuilds the FAISS structure from the kept vectors (deletes are rare;
HNSW has no true delete), and the deleted id is remembered: ids are never reused, so an add of it that
arrives after the delete (a request that raced the delete, or a replica's change feed replaying an older
insert, service/feed.py) is stale and skipped, and a deleted keyframe never comes back.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from model.bev import BevConfig
from model.rerank import COLUMN_POOL, ROW_POOL
from service.alignment_cache import AlignmentInputCache
from service.bev_cache import BevGridCache
from service.verification_cache import VerificationCloudCache

# First search asks for this many times k candidates, then doubles until k pass the filters or all were seen.
OVERSAMPLE = 4


@dataclass(frozen=True)
class Entry:
    keyframe_id: int
    descriptor: np.ndarray
    position: np.ndarray  # (3,)
    timestamp: float
    session_id: str
    ring_key: np.ndarray | None = None  # None: this keyframe is never a ring-key candidate
    planar_axes: np.ndarray | None = None  # (2, 2): the x, y block of the pose's rotation; None = identity


def cosine_to_similarity(cos: np.ndarray | float) -> np.ndarray | float:
    """Eq. 11: Sim = (cos + 1) / 2."""
    return (np.asarray(cos) + 1.0) / 2.0


class MapIndex:
    """One map's vectors. Thread-safe: searches and writes take a lock."""

    def __init__(self, dim: int, kind: str = "flat", hnsw_m: int = 32, hnsw_ef_search: int = 256,
                 bev_grid_capacity: int = 0, bev_grid_cells: int | None = None,
                 alignment_capacity: int = 0, verification_capacity: int = 0) -> None:
        if kind not in ("flat", "hnsw"):
            raise ValueError(f"unknown index kind {kind!r}")
        self.dim = dim
        self.kind = kind
        self._hnsw_m = hnsw_m
        self._ef = hnsw_ef_search
        self._lock = threading.Lock()
        self._ids: list[int] = []
        self._vectors = np.zeros((0, dim), dtype=np.float32)
        self._positions = np.zeros((0, 3), dtype=np.float64)
        self._axes = np.zeros((0, 2, 2), dtype=np.float64)
        self._times = np.zeros(0, dtype=np.float64)
        self._sessions: list[str] = []
        self._ring_keys: np.ndarray | None = None  # [n, rings] float32, NaN rows where unknown
        self._row_of: dict[int, int] = {}  # keyframe id -> row
        self._removed: set[int] = set()  # deleted keyframe ids: never added again
        self._faiss = self._new_faiss()
        # the BEV grids of recently re-ranked keyframes (service/bev_cache.py), dropped with their keyframes
        self.bev_grids = BevGridCache(bev_grid_capacity, bev_grid_cells or BevConfig().cells)
        # the pooled range images of recently re-ranked keyframes (service/alignment_cache.py), likewise
        self.alignment_inputs = AlignmentInputCache(alignment_capacity, ROW_POOL, COLUMN_POOL)
        # the prepared registration clouds of recently verified keyframes (service/verification_cache.py)
        self.verification_clouds = VerificationCloudCache(verification_capacity)

    def _new_faiss(self):  # noqa: ANN202 - faiss has no type stubs
        import faiss

        if self.kind == "hnsw":
            index = faiss.IndexHNSWFlat(self.dim, self._hnsw_m, faiss.METRIC_INNER_PRODUCT)
            index.hnsw.efSearch = self._ef
            return index
        return faiss.IndexFlatIP(self.dim)

    def __len__(self) -> int:
        return len(self._ids)

    def add(self, entries: Iterable[Entry]) -> int:
        """Append entries; returns how many were new. One whose keyframe is already indexed is skipped (an
        insert racing a re-embed's rebuild may find its row already read from the store; a replica's change
        feed replays its own inserts), and so is one that was deleted."""
        entries = list(entries)
        with self._lock:
            return self._add_locked(entries)

    def _add_locked(self, entries: list[Entry]) -> int:
        present: set[int] = set()  # ids of this batch; those already indexed are in self._row_of
        fresh = []
        for e in entries:
            kid = e.keyframe_id
            if kid not in self._row_of and kid not in present and kid not in self._removed:
                present.add(kid)
                fresh.append(e)
        entries = fresh
        if not entries:
            return 0
        vecs = np.stack([np.asarray(e.descriptor, dtype=np.float32) for e in entries])
        if vecs.shape[1] != self.dim:
            raise ValueError(f"descriptor dim {vecs.shape[1]} != index dim {self.dim}")
        widths = {len(e.ring_key) for e in entries if e.ring_key is not None}
        if self._ring_keys is not None:
            widths.add(self._ring_keys.shape[1])
        if len(widths) > 1:  # checked before anything changes, so a refused batch leaves the index as it was
            raise ValueError(f"ring keys of different lengths {sorted(widths)}")
        self._faiss.add(np.ascontiguousarray(vecs))
        self._row_of.update((e.keyframe_id, len(self._ids) + i) for i, e in enumerate(entries))
        self._ids.extend(e.keyframe_id for e in entries)
        self._vectors = np.concatenate([self._vectors, vecs])
        self._positions = np.concatenate([self._positions, np.stack([e.position for e in entries])])
        axes = [np.eye(2) if e.planar_axes is None else e.planar_axes for e in entries]
        self._axes = np.concatenate([self._axes, np.stack(axes)])
        self._times = np.concatenate([self._times, [e.timestamp for e in entries]])
        self._sessions.extend(e.session_id for e in entries)
        self._append_ring_keys(entries)
        return len(entries)

    def _append_ring_keys(self, entries: list[Entry]) -> None:
        known = [e.ring_key for e in entries if e.ring_key is not None]
        if self._ring_keys is None and not known:
            return
        width = len(known[0]) if self._ring_keys is None else self._ring_keys.shape[1]
        if self._ring_keys is None:  # every row before these had no key
            self._ring_keys = np.full((len(self._ids) - len(entries), width), np.nan, dtype=np.float32)
        rows = np.full((len(entries), width), np.nan, dtype=np.float32)
        for i, e in enumerate(entries):
            if e.ring_key is not None:
                rows[i] = e.ring_key
        self._ring_keys = np.concatenate([self._ring_keys, rows])

    def remove(self, keyframe_ids: Iterable[int]) -> int:
        """Drop these keyframes (returns how many were indexed) and refuse any later add of them."""
        drop = set(keyframe_ids)
        with self._lock:
            self._removed |= drop
            keep = np.array([i not in drop for i in self._ids], dtype=bool)
            removed = int((~keep).sum())
            if removed == 0:
                return 0
            self._ids = [i for i, k in zip(self._ids, keep, strict=True) if k]
            self._row_of = {kid: row for row, kid in enumerate(self._ids)}
            self._sessions = [s for s, k in zip(self._sessions, keep, strict=True) if k]
            self._vectors = self._vectors[keep]
            self._positions = self._positions[keep]
            self._axes = self._axes[keep]
            self._times = self._times[keep]
            if self._ring_keys is not None:
                self._ring_keys = self._ring_keys[keep]
            self._faiss = self._new_faiss()
            if len(self._ids):
                self._faiss.add(np.ascontiguousarray(self._vectors))
            self.bev_grids.discard(drop)
            self.alignment_inputs.discard(drop)
            self.verification_clouds.discard(drop)
            return removed

    def replace_all(self, entries: Iterable[Entry]) -> None:
        """Drop everything and add ``entries`` (re-embedding). ``entries`` (a store read) is consumed before
        the lock is taken, so searches meanwhile see the old contents, never an empty or half-built index.
        Deleted ids stay deleted (the read may predate a delete)."""
        entries = list(entries)
        with self._lock:
            self._ids, self._sessions = [], []
            self._vectors = np.zeros((0, self.dim), dtype=np.float32)
            self._positions = np.zeros((0, 3), dtype=np.float64)
            self._axes = np.zeros((0, 2, 2), dtype=np.float64)
            self._times = np.zeros(0, dtype=np.float64)
            self._ring_keys = None
            self._row_of = {}
            self._faiss = self._new_faiss()
            self._add_locked(entries)

    def ring_keys_of(self, keyframe_ids: list[int]) -> np.ndarray | None:
        """The stored ring keys ``[len(keyframe_ids), rings]`` of those keyframes, a NaN row for one that has
        none or is not indexed; None when no keyframe of the map has a key."""
        with self._lock:
            if self._ring_keys is None:
                return None
            out = np.full((len(keyframe_ids), self._ring_keys.shape[1]), np.nan, dtype=np.float32)
            for i, kid in enumerate(keyframe_ids):
                row = self._row_of.get(kid)
                if row is not None:
                    out[i] = self._ring_keys[row]
            return out

    def positions_of(self, keyframe_ids: list[int]) -> np.ndarray:
        """The indexed map positions ``[len(keyframe_ids), 3]`` of those keyframes; a NaN row for one that
        is not indexed (deleted meanwhile)."""
        return self.planar_poses_of(keyframe_ids)[:, :3, 3]

    def planar_poses_of(self, keyframe_ids: list[int]) -> np.ndarray:
        """The keyframes' poses ``[len(keyframe_ids), 4, 4]`` as the index holds them: the map position and
        the x, y block of the rotation (z left unturned); a NaN pose for one that is not indexed."""
        with self._lock:
            out = np.full((len(keyframe_ids), 4, 4), np.nan, dtype=np.float64)
            for i, kid in enumerate(keyframe_ids):
                row = self._row_of.get(kid)
                if row is not None:
                    out[i] = np.eye(4)
                    out[i, :2, :2] = self._axes[row]
                    out[i, :3, 3] = self._positions[row]
            return out

    def excluded_positions(self, session_id: str | None, timestamp: float | None, within_s: float | None,
                           last_n: int | None, exclude_ids: Iterable[int], prior_xyz: np.ndarray | None,
                           radius_m: float | None) -> np.ndarray:
        """Boolean mask over the internal rows that the query filters exclude."""
        n = len(self._ids)
        mask = np.zeros(n, dtype=bool)
        ids = set(exclude_ids)
        if ids:
            mask |= np.array([i in ids for i in self._ids], dtype=bool)
        if session_id is not None and (within_s is not None or last_n):
            same = np.array([s == session_id for s in self._sessions], dtype=bool)
            if within_s is not None and timestamp is not None:
                mask |= same & (np.abs(self._times - timestamp) < within_s)
            if last_n:
                rows = np.nonzero(same)[0]  # insertion order == row order
                mask[rows[-last_n:]] = True
        if prior_xyz is not None and radius_m is not None:
            mask |= np.linalg.norm(self._positions - prior_xyz[None, :], axis=1) > radius_m
        return mask

    def search(self, query: np.ndarray, k: int, excluded: Callable[[], np.ndarray] | None = None,
               min_similarity: float = 0.0) -> list[tuple[int, float]]:
        """Top-k (keyframe id, Eq. 11 similarity), best first, skipping excluded rows.

        Args:
            query: (D,) descriptor.
            excluded: computes the exclusion mask under the index lock (see ``excluded_positions``).
        """
        q = np.ascontiguousarray(np.asarray(query, dtype=np.float32).reshape(1, -1))
        with self._lock:
            n = len(self._ids)
            if n == 0:
                return []
            mask = excluded() if excluded is not None else np.zeros(n, dtype=bool)
            want = min(n, k * OVERSAMPLE + int(mask.sum()))
            while True:
                if self.kind == "hnsw":
                    self._faiss.hnsw.efSearch = max(self._ef, want)
                scores, rows = self._faiss.search(q, want)
                hits = []
                below_min = False  # results come best first: past min_similarity, more candidates won't help
                for score, row in zip(scores[0], rows[0], strict=True):
                    if row < 0 or mask[row]:
                        continue
                    sim = float(cosine_to_similarity(float(score)))
                    if sim < min_similarity:
                        below_min = True
                        break
                    hits.append((self._ids[row], min(1.0, max(0.0, sim))))
                if len(hits) >= k or want >= n or below_min:
                    return hits[:k]
                want = min(n, want * 2)


    def ring_key_neighbours(self, query_key: np.ndarray, query: np.ndarray, r: int, skip: set[int],
                            excluded: Callable[[], np.ndarray] | None = None,
                            min_similarity: float = 0.0) -> list[tuple[int, float]]:
        """Up to ``r`` (keyframe id, Eq. 11 similarity) nearest to ``query_key`` by ring-key distance, nearest
        first: Scan Context's candidate stage, beside the descriptor's. Skipped: ids in ``skip`` (already
        candidates), rows the filters exclude, rows without a key, and rows whose descriptor similarity to
        ``query`` is below ``min_similarity`` (so every filter of ``search`` holds here too)."""
        q = np.asarray(query, dtype=np.float32).reshape(-1)
        with self._lock:
            if r <= 0 or self._ring_keys is None or len(self._ids) == 0:
                return []
            mask = excluded() if excluded is not None else np.zeros(len(self._ids), dtype=bool)
            distance = np.linalg.norm(self._ring_keys - np.asarray(query_key, dtype=np.float32)[None], axis=1)
            usable = ~mask & np.isfinite(distance)
            if min_similarity > 0:  # every row's similarity is needed only to apply this filter
                usable &= cosine_to_similarity(self._vectors @ q) >= min_similarity
            rows = np.nonzero(usable)[0]
            want = min(len(rows), r + len(skip))  # enough that r remain after dropping the skipped ids
            if want < len(rows):
                rows = rows[np.argpartition(distance[rows], want - 1)[:want]]
            nearest = rows[np.argsort(distance[rows], kind="stable")]
            chosen = [row for row in nearest if self._ids[row] not in skip][:r]
            similarity = cosine_to_similarity(self._vectors[chosen] @ q) if chosen else np.zeros(0)
            return [(self._ids[row], float(min(1.0, max(0.0, sim))))
                    for row, sim in zip(chosen, similarity, strict=True)]


class IndexRegistry:
    """Map id -> MapIndex."""

    def __init__(self, dim: int, hnsw_m: int, hnsw_ef_search: int, bev_grid_capacity: int = 0,
                 bev_grid_cells: int | None = None, alignment_capacity: int = 0,
                 verification_capacity: int = 0) -> None:
        self.dim = dim
        self._hnsw_m = hnsw_m
        self._ef = hnsw_ef_search
        self._bev_grid_capacity = bev_grid_capacity
        self._bev_grid_cells = bev_grid_cells  # the side of the service's grids (Settings.bev_config)
        self._alignment_capacity = alignment_capacity
        self._verification_capacity = verification_capacity
        self._indexes: dict[int, MapIndex] = {}
        self._lock = threading.Lock()

    def create(self, map_id: int, kind: str) -> MapIndex:
        index = MapIndex(self.dim, kind, self._hnsw_m, self._ef, self._bev_grid_capacity,
                         self._bev_grid_cells, self._alignment_capacity, self._verification_capacity)
        with self._lock:
            self._indexes[map_id] = index
        return index

    def get(self, map_id: int) -> MapIndex | None:
        with self._lock:
            return self._indexes.get(map_id)

    def drop(self, map_id: int) -> None:
        with self._lock:
            self._indexes.pop(map_id, None)

    def total(self) -> dict[int, int]:
        with self._lock:
            return {m: len(i) for m, i in self._indexes.items()}
