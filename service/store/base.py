"""The ``MapStore`` interface, with two implementations: SQLite (embedded, one process) and PostgreSQL
(shared by several replicas, with a change feed that keeps each replica's FAISS indexes in step).

The store is the source of truth. Every method that writes returns only after the write is durable.
Blobs (column features, range images) are opaque compressed bytes here; service/codec.py packs them.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np


class StoreError(Exception):
    """Base of store failures that the API turns into 4xx answers."""


class MapExists(StoreError):
    pass


class MapGone(StoreError):
    """The map was deleted (by a concurrent request) before the write could happen."""


class LastAdminKey(StoreError):
    """Deleting this key would leave no admin key, and with it no way to manage keys or maps."""


@dataclass(frozen=True)
class MapRecord:
    id: int
    name: str
    geometry: dict[str, Any]
    index_kind: str
    description: str
    keep_range_images: bool
    created_at: float
    model_checksum: str
    store_column_features: bool = True


@dataclass(frozen=True)
class NewKeyframe:
    pose: np.ndarray  # (4, 4) float64
    timestamp: float
    robot_id: str
    session_id: str
    tags: list[str]
    metadata: dict[str, Any]
    descriptor: np.ndarray  # (D,) float32
    column_features: bytes  # compressed (service/codec.py); b"" when the map recomputes them
    range_image: bytes | None  # compressed, or None when the map does not keep them
    model_checksum: str
    ring_key: np.ndarray | None = None  # Scan Context ring key of the stored range image


@dataclass(frozen=True)
class KeyframeRecord:
    id: int
    map_id: int
    pose: np.ndarray
    timestamp: float
    robot_id: str
    session_id: str
    tags: list[str]
    metadata: dict[str, Any]
    descriptor: np.ndarray
    created_at: float
    has_range_image: bool
    model_checksum: str
    ring_key: np.ndarray | None = None  # None: not computed yet (service/ring_keys.py fills it in)


@dataclass(frozen=True)
class NewClosure:
    """A loop closure found by localize (add=true): the new keyframe's accepted hit on an older one.

    ``relative_pose`` ``[4, 4]`` is matched_T_new (the new keyframe's sensor in the matched keyframe's
    frame, the hit's ``relative_pose``), ``information`` ``[6, 6]`` its information matrix (tx, ty, tz,
    rx, ry, rz)."""

    keyframe_id: int  # the new keyframe (the localize scan)
    matched_id: int  # the older keyframe it closes the loop with
    relative_pose: np.ndarray
    information: np.ndarray
    yaw_deg: float
    verified_overlap: float
    fitness_rmse_m: float | None
    similarity: float


@dataclass(frozen=True, kw_only=True)
class ClosureRecord(NewClosure):
    id: int
    map_id: int
    created_at: float


@dataclass(frozen=True)
class ApiKeyRecord:
    id: int
    name: str
    role: str
    key_hash: str
    created_at: float


@dataclass(frozen=True)
class Embedding:
    """A re-embedded keyframe: new descriptor and column features from the stored range image."""

    keyframe_id: int
    descriptor: np.ndarray
    column_features: bytes


@dataclass(frozen=True)
class MapSnapshotRows:
    """Everything of one map, for snapshots: the map row and its keyframes with their blobs."""

    map: MapRecord
    keyframes: list[tuple[KeyframeRecord, bytes, bytes | None]] = field(default_factory=list)


class ChangeKind(StrEnum):
    """What a change-log row says happened (service/feed.py applies each to a replica's indexes)."""

    MAP_CREATED = "map_created"
    MAP_IMPORTED = "map_imported"
    MAP_DELETED = "map_deleted"
    MAP_REEMBEDDED = "map_reembedded"
    KEYFRAMES_ADDED = "keyframes_added"
    KEYFRAME_DELETED = "keyframe_deleted"


@dataclass(frozen=True)
class Change:
    """One row of a store's change log, written in the transaction of the write it describes."""

    seq: int  # increases in commit order
    kind: ChangeKind
    map_id: int
    map_name: str
    keyframe_ids: tuple[int, ...] = ()


class ChangeFeed(ABC):
    """A store's ordered change log, for replicas that share the store (service/feed.py follows it)."""

    @abstractmethod
    def head(self) -> int:
        """The newest sequence number (0 for an empty log)."""

    @abstractmethod
    def changes_after(self, seq: int, limit: int) -> list[Change]:
        """Up to ``limit`` changes with a sequence number above ``seq``, in order."""

    @abstractmethod
    def pruned_through(self) -> int:
        """The newest sequence number removed by ``prune`` (0 if none): a follower whose position is older
        has missed changes and must rebuild from the store."""

    @abstractmethod
    def prune(self, before: float) -> int:
        """Remove the changes logged before the Unix time ``before`` (a prefix of the log); returns how
        many."""

    @abstractmethod
    def wait(self, timeout_s: float) -> bool:
        """Block until the log may have grown (True) or ``timeout_s`` passed (False). A wake-up is only a
        hint: a follower reads ``changes_after`` its own position either way, so a missed one costs at most
        ``timeout_s`` of delay."""

    @abstractmethod
    def close(self) -> None: ...


class MapStore(ABC):
    def open_change_feed(self) -> ChangeFeed | None:
        """The store's change feed, or None when the store has no other writer than this process
        (SQLite): then this process's own writes are all that changes its indexes."""
        return None

    # ------------------------------------------------------------------ maps
    @abstractmethod
    def create_map(self, name: str, geometry: dict[str, Any], index_kind: str, description: str,
                   keep_range_images: bool, model_checksum: str,
                   store_column_features: bool = True,
                   keyframes: Sequence[NewKeyframe] = (),
                   closures: Sequence[NewClosure] = ()) -> MapRecord:
        """Raises MapExists when the name is taken. ``keyframes`` and ``closures`` are inserted in the same
        transaction (snapshot import: a crash leaves either the whole map or nothing).

        In ``closures``, ``keyframe_id`` and ``matched_id`` are 0-based indices into ``keyframes``, not ids
        (the new keyframes have none before the transaction): the store resolves each to the id it gave that
        keyframe, and inserts the closures in list order (ids increasing) after the keyframes. An index out
        of range raises ``ValueError`` and writes nothing. A port needs only this: insert the keyframes
        collecting their ids in order, then the closures with ``ids[index]``, all in one transaction."""

    @abstractmethod
    def get_map(self, name: str) -> MapRecord | None: ...

    @abstractmethod
    def list_maps(self, after: str | None, limit: int) -> list[MapRecord]:
        """Maps ordered by name, strictly after ``after``."""

    @abstractmethod
    def delete_map(self, map_id: int) -> None:
        """Deletes the map and all its keyframes and loop closures."""

    @abstractmethod
    def map_stats(self, map_id: int) -> tuple[int, int]:
        """(keyframe count, stored bytes)."""

    # ------------------------------------------------------------------ keyframes
    @abstractmethod
    def add_keyframes(self, map_id: int, frames: list[NewKeyframe]) -> list[KeyframeRecord]:
        """All or nothing, in one transaction; ids increase in list order. MapGone if the map was deleted."""

    @abstractmethod
    def get_keyframe(self, map_id: int, keyframe_id: int) -> KeyframeRecord | None: ...

    @abstractmethod
    def get_keyframes(self, map_id: int, ids: list[int]) -> dict[int, KeyframeRecord]: ...

    @abstractmethod
    def list_keyframes(self, map_id: int, after_id: int, limit: int) -> list[KeyframeRecord]:
        """Keyframes ordered by id, strictly after ``after_id``."""

    @abstractmethod
    def iter_keyframes(self, map_id: int) -> Iterator[KeyframeRecord]:
        """All keyframes of a map in id order (index rebuild)."""

    @abstractmethod
    def delete_keyframe(self, map_id: int, keyframe_id: int) -> bool: ...

    @abstractmethod
    def get_column_features(self, ids: list[int]) -> dict[int, bytes]: ...

    @abstractmethod
    def get_range_images(self, ids: list[int]) -> dict[int, bytes | None]: ...

    @abstractmethod
    def iter_range_images(self, map_id: int) -> Iterator[tuple[int, bytes | None]]:
        """(keyframe id, compressed range image or None), id order."""

    @abstractmethod
    def set_ring_keys(self, keys: dict[int, np.ndarray]) -> None:
        """Store the ring keys of existing keyframes (by id); ids that no longer exist are ignored."""

    @abstractmethod
    def update_embeddings(self, map_id: int, rows: list[Embedding], model_checksum: str) -> None:
        """Replace descriptors and features and stamp the map with ``model_checksum``, in one transaction."""

    @abstractmethod
    def snapshot_rows(self, map_id: int) -> MapSnapshotRows: ...

    # ------------------------------------------------------------------ loop closures
    @abstractmethod
    def add_closures(self, map_id: int, closures: list[NewClosure]) -> list[ClosureRecord]:
        """Insert in one transaction, ids increasing in list order. A closure whose keyframes are not both
        in the map (deleted meanwhile) is skipped. A closure goes with either of its keyframes and with its
        map (deleting them deletes it)."""

    @abstractmethod
    def list_closures(self, map_id: int, after_id: int, limit: int) -> list[ClosureRecord]:
        """Closures ordered by id, strictly after ``after_id``."""

    # ------------------------------------------------------------------ api keys
    @abstractmethod
    def add_api_key(self, name: str, role: str, key_hash: str) -> ApiKeyRecord: ...

    @abstractmethod
    def find_api_key(self, key_hash: str) -> ApiKeyRecord | None: ...

    @abstractmethod
    def list_api_keys(self) -> list[ApiKeyRecord]: ...

    @abstractmethod
    def delete_api_key(self, key_id: int) -> bool:
        """False when there is no such key; raises LastAdminKey (nothing deleted) for the only admin key."""

    @abstractmethod
    def close(self) -> None: ...
