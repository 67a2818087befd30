"""The embedded default store: one SQLite file in WAL mode.

Durability: ``synchronous=FULL``. In WAL mode NORMAL only syncs at checkpoints, so a power cut can lose
the last acknowledged transactions; FULL fsyncs the WAL on every commit, which is what "an acknowledged
write survives a crash" needs. One connection is shared by the service's threads behind a lock; SQLite
serialises writers anyway.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.store.base import (
    ApiKeyRecord,
    ClosureRecord,
    Embedding,
    KeyframeRecord,
    LastAdminKey,
    MapExists,
    MapGone,
    MapRecord,
    MapSnapshotRows,
    MapStore,
    NewClosure,
    NewKeyframe,
)

SCHEMA_VERSION = 1
BUSY_TIMEOUT_S = 30.0
ITER_CHUNK = 512
# The store holds the API key hashes and every map: only its owner may read it.
PRIVATE_DIR_MODE = 0o700
PRIVATE_FILE_MODE = 0o600
SIDE_FILES = ("-wal", "-shm", "-journal")  # SQLite gives these the main file's permissions

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS maps (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL UNIQUE,
    geometry TEXT NOT NULL,
    index_kind TEXT NOT NULL,
    description TEXT NOT NULL,
    keep_range_images INTEGER NOT NULL,
    created_at REAL NOT NULL,
    model_checksum TEXT NOT NULL,
    store_column_features INTEGER NOT NULL DEFAULT 1
);
CREATE TABLE IF NOT EXISTS keyframes (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    map_id INTEGER NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    pose BLOB NOT NULL,
    timestamp REAL NOT NULL,
    robot_id TEXT NOT NULL,
    session_id TEXT NOT NULL,
    tags TEXT NOT NULL,
    metadata TEXT NOT NULL,
    descriptor BLOB NOT NULL,
    column_features BLOB NOT NULL,
    range_image BLOB,
    created_at REAL NOT NULL,
    model_checksum TEXT NOT NULL,
    ring_key BLOB
);
CREATE INDEX IF NOT EXISTS keyframes_map ON keyframes(map_id, id);
-- Loop closures found by localize (add=true); they go with either keyframe and with the map.
CREATE TABLE IF NOT EXISTS closures (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    map_id INTEGER NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    keyframe_id INTEGER NOT NULL REFERENCES keyframes(id) ON DELETE CASCADE,
    matched_id INTEGER NOT NULL REFERENCES keyframes(id) ON DELETE CASCADE,
    relative_pose BLOB NOT NULL,
    information BLOB NOT NULL,
    yaw_deg REAL NOT NULL,
    verified_overlap REAL NOT NULL,
    fitness_rmse_m REAL,
    similarity REAL NOT NULL,
    created_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS closures_map ON closures(map_id, id);
CREATE INDEX IF NOT EXISTS closures_keyframe ON closures(keyframe_id);
CREATE INDEX IF NOT EXISTS closures_matched ON closures(matched_id);
CREATE TABLE IF NOT EXISTS api_keys (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL,
    role TEXT NOT NULL,
    key_hash TEXT NOT NULL UNIQUE,
    created_at REAL NOT NULL
);
"""

_MAP_COLS = ("id, name, geometry, index_kind, description, keep_range_images, created_at, model_checksum, "
             "store_column_features")
_CLOSURE_COLS = ("id, map_id, keyframe_id, matched_id, relative_pose, information, yaw_deg, "
                 "verified_overlap, fitness_rmse_m, similarity, created_at")
_KF_COLS = ("id, map_id, pose, timestamp, robot_id, session_id, tags, metadata, descriptor, created_at, "
            "range_image IS NOT NULL, model_checksum, ring_key")


def _map(row: tuple[Any, ...]) -> MapRecord:
    return MapRecord(id=row[0], name=row[1], geometry=json.loads(row[2]), index_kind=row[3],
                     description=row[4], keep_range_images=bool(row[5]), created_at=row[6],
                     model_checksum=row[7], store_column_features=bool(row[8]))


def _kf(row: tuple[Any, ...]) -> KeyframeRecord:
    return KeyframeRecord(
        id=row[0], map_id=row[1], pose=np.frombuffer(row[2], dtype="<f8").reshape(4, 4).copy(),
        timestamp=row[3], robot_id=row[4], session_id=row[5], tags=json.loads(row[6]),
        metadata=json.loads(row[7]), descriptor=np.frombuffer(row[8], dtype="<f4").copy(), created_at=row[9],
        has_range_image=bool(row[10]), model_checksum=row[11],
        ring_key=None if row[12] is None else np.frombuffer(row[12], dtype="<f4").copy())


def _closure(row: tuple[Any, ...]) -> ClosureRecord:
    return ClosureRecord(
        id=row[0], map_id=row[1], keyframe_id=row[2], matched_id=row[3],
        relative_pose=np.frombuffer(row[4], dtype="<f8").reshape(4, 4).copy(),
        information=np.frombuffer(row[5], dtype="<f8").reshape(6, 6).copy(), yaw_deg=row[6],
        verified_overlap=row[7], fitness_rmse_m=row[8], similarity=row[9], created_at=row[10])


def _key(row: tuple[Any, ...]) -> ApiKeyRecord:
    return ApiKeyRecord(id=row[0], name=row[1], role=row[2], key_hash=row[3], created_at=row[4])


class SqliteMapStore(MapStore):
    def __init__(self, path: Path | str) -> None:
        path = Path(path)
        _private_file(path)
        self._lock = threading.RLock()
        self._db = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, check_same_thread=False,
                                   isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        self._migrate()
        self._db.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)",
                         (str(SCHEMA_VERSION),))

    def _migrate(self) -> None:
        """Columns added after the first release (stores written by an older build)."""
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(maps)")}
        if "store_column_features" not in columns:
            self._db.execute("ALTER TABLE maps ADD COLUMN store_column_features INTEGER NOT NULL DEFAULT 1")
        if "ring_key" not in {row[1] for row in self._db.execute("PRAGMA table_info(keyframes)")}:
            self._db.execute("ALTER TABLE keyframes ADD COLUMN ring_key BLOB")  # filled in at start-up

    # ------------------------------------------------------------------ plumbing
    def _tx(self) -> _Transaction:
        return _Transaction(self._db, self._lock)

    def _one(self, sql: str, args: tuple[Any, ...] = ()) -> tuple[Any, ...] | None:
        with self._lock:
            return self._db.execute(sql, args).fetchone()

    def _all(self, sql: str, args: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # ------------------------------------------------------------------ maps
    def create_map(self, name: str, geometry: dict[str, Any], index_kind: str, description: str,
                   keep_range_images: bool, model_checksum: str,
                   store_column_features: bool = True,
                   keyframes: Sequence[NewKeyframe] = ()) -> MapRecord:
        with self._tx() as cur:
            try:
                cur.execute(
                    "INSERT INTO maps(name, geometry, index_kind, description, keep_range_images, created_at,"
                    " model_checksum, store_column_features) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (name, json.dumps(geometry), index_kind, description, int(keep_range_images), time.time(),
                     model_checksum, int(store_column_features)))
            except sqlite3.IntegrityError as exc:
                raise MapExists(f"a map named {name!r} exists") from exc
            self._insert_keyframes(cur, int(cur.lastrowid), keyframes)
            # Read back inside the transaction: once committed, an admin's delete of the new map may win the
            # lock first (it found the map by name), and a read-back after the commit would find nothing.
            record = self.get_map(name)
        if record is None:  # pragma: no cover - the insert above is in this transaction
            raise RuntimeError("map vanished inside its own transaction")
        return record

    def get_map(self, name: str) -> MapRecord | None:
        row = self._one(f"SELECT {_MAP_COLS} FROM maps WHERE name = ?", (name,))
        return _map(row) if row else None

    def list_maps(self, after: str | None, limit: int) -> list[MapRecord]:
        rows = self._all(f"SELECT {_MAP_COLS} FROM maps WHERE name > ? ORDER BY name LIMIT ?",
                         (after or "", limit))
        return [_map(r) for r in rows]

    def delete_map(self, map_id: int) -> None:
        with self._tx() as cur:
            cur.execute("DELETE FROM keyframes WHERE map_id = ?", (map_id,))
            cur.execute("DELETE FROM maps WHERE id = ?", (map_id,))

    def map_stats(self, map_id: int) -> tuple[int, int]:
        row = self._one(
            "SELECT COUNT(*), COALESCE(SUM(LENGTH(descriptor) + LENGTH(column_features) + "
            "COALESCE(LENGTH(range_image), 0) + LENGTH(pose) + LENGTH(metadata) + LENGTH(tags)), 0) "
            "FROM keyframes WHERE map_id = ?", (map_id,))
        return (int(row[0]), int(row[1])) if row else (0, 0)

    # ------------------------------------------------------------------ keyframes
    def add_keyframes(self, map_id: int, frames: list[NewKeyframe]) -> list[KeyframeRecord]:
        with self._tx() as cur:
            if cur.execute("SELECT 1 FROM maps WHERE id = ?", (map_id,)).fetchone() is None:
                raise MapGone(f"map {map_id} no longer exists")
            ids = self._insert_keyframes(cur, map_id, frames)
            # Read back inside the transaction: once committed, a concurrent map delete could remove the rows.
            found = self.get_keyframes(map_id, ids)
        return [found[i] for i in ids]

    @staticmethod
    def _insert_keyframes(cur: sqlite3.Cursor, map_id: int, frames: Sequence[NewKeyframe]) -> list[int]:
        now = time.time()
        ids = []
        for f in frames:
            cur.execute(
                "INSERT INTO keyframes(map_id, pose, timestamp, robot_id, session_id, tags, metadata,"
                " descriptor, column_features, range_image, created_at, model_checksum, ring_key)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (map_id, np.asarray(f.pose, dtype="<f8").tobytes(), f.timestamp, f.robot_id, f.session_id,
                 json.dumps(f.tags), json.dumps(f.metadata), np.asarray(f.descriptor, dtype="<f4").tobytes(),
                 f.column_features, f.range_image, now, f.model_checksum,
                 None if f.ring_key is None else np.asarray(f.ring_key, dtype="<f4").tobytes()))
            ids.append(int(cur.lastrowid))
        return ids

    def get_keyframe(self, map_id: int, keyframe_id: int) -> KeyframeRecord | None:
        row = self._one(f"SELECT {_KF_COLS} FROM keyframes WHERE map_id = ? AND id = ?",
                        (map_id, keyframe_id))
        return _kf(row) if row else None

    def get_keyframes(self, map_id: int, ids: list[int]) -> dict[int, KeyframeRecord]:
        out: dict[int, KeyframeRecord] = {}
        for start in range(0, len(ids), ITER_CHUNK):
            chunk = [int(i) for i in ids[start:start + ITER_CHUNK]]
            marks = ",".join("?" * len(chunk))
            for row in self._all(f"SELECT {_KF_COLS} FROM keyframes WHERE map_id = ? AND id IN ({marks})",
                                 (map_id, *chunk)):
                rec = _kf(row)
                out[rec.id] = rec
        return out

    def list_keyframes(self, map_id: int, after_id: int, limit: int) -> list[KeyframeRecord]:
        rows = self._all(f"SELECT {_KF_COLS} FROM keyframes WHERE map_id = ? AND id > ? ORDER BY id LIMIT ?",
                         (map_id, after_id, limit))
        return [_kf(r) for r in rows]

    def iter_keyframes(self, map_id: int) -> Iterator[KeyframeRecord]:
        last = 0
        while True:
            page = self.list_keyframes(map_id, last, ITER_CHUNK)
            if not page:
                return
            yield from page
            last = page[-1].id

    def delete_keyframe(self, map_id: int, keyframe_id: int) -> bool:
        with self._tx() as cur:
            cur.execute("DELETE FROM keyframes WHERE map_id = ? AND id = ?", (map_id, keyframe_id))
            return cur.rowcount > 0

    def get_column_features(self, ids: list[int]) -> dict[int, bytes]:
        out: dict[int, bytes] = {}
        for start in range(0, len(ids), ITER_CHUNK):
            chunk = [int(i) for i in ids[start:start + ITER_CHUNK]]
            marks = ",".join("?" * len(chunk))
            for kid, blob in self._all(f"SELECT id, column_features FROM keyframes WHERE id IN ({marks})",
                                       tuple(chunk)):
                out[int(kid)] = bytes(blob)
        return out

    def get_range_images(self, ids: list[int]) -> dict[int, bytes | None]:
        out: dict[int, bytes | None] = {}
        for start in range(0, len(ids), ITER_CHUNK):
            chunk = [int(i) for i in ids[start:start + ITER_CHUNK]]
            marks = ",".join("?" * len(chunk))
            for kid, blob in self._all(f"SELECT id, range_image FROM keyframes WHERE id IN ({marks})",
                                       tuple(chunk)):
                out[int(kid)] = bytes(blob) if blob is not None else None
        return out

    def iter_range_images(self, map_id: int) -> Iterator[tuple[int, bytes | None]]:
        last = 0
        while True:
            rows = self._all("SELECT id, range_image FROM keyframes WHERE map_id = ? AND id > ? ORDER BY id "
                             "LIMIT ?", (map_id, last, ITER_CHUNK))
            if not rows:
                return
            for kid, blob in rows:
                yield int(kid), (bytes(blob) if blob is not None else None)
            last = int(rows[-1][0])

    def set_ring_keys(self, keys: dict[int, np.ndarray]) -> None:
        with self._tx() as cur:
            cur.executemany("UPDATE keyframes SET ring_key = ? WHERE id = ?",
                            [(np.asarray(key, dtype="<f4").tobytes(), int(kid)) for kid, key in keys.items()])

    def update_embeddings(self, map_id: int, rows: list[Embedding], model_checksum: str) -> None:
        with self._tx() as cur:
            for e in rows:
                cur.execute("UPDATE keyframes SET descriptor = ?, column_features = ?, model_checksum = ? "
                            "WHERE map_id = ? AND id = ?",
                            (np.asarray(e.descriptor, dtype="<f4").tobytes(), e.column_features,
                             model_checksum, map_id, e.keyframe_id))
            cur.execute("UPDATE maps SET model_checksum = ? WHERE id = ?", (model_checksum, map_id))

    def snapshot_rows(self, map_id: int) -> MapSnapshotRows:
        # One consistent view: the store lock (re-entrant) keeps writers out between the reads below, so a
        # keyframe inserted or deleted meanwhile cannot be missing from one of them.
        with self._lock:
            row = self._one(f"SELECT {_MAP_COLS} FROM maps WHERE id = ?", (map_id,))
            if row is None:
                raise KeyError(map_id)
            blobs = {int(k): (bytes(c), bytes(r) if r is not None else None) for k, c, r in self._all(
                "SELECT id, column_features, range_image FROM keyframes WHERE map_id = ?", (map_id,))}
            frames = [(kf, *blobs[kf.id]) for kf in self.iter_keyframes(map_id)]
        return MapSnapshotRows(map=_map(row), keyframes=frames)

    # ------------------------------------------------------------------ loop closures
    def add_closures(self, map_id: int, closures: list[NewClosure]) -> list[ClosureRecord]:
        now = time.time()
        ids = []
        with self._tx() as cur:
            for c in closures:
                # both keyframes must still be in this map (a concurrent delete may have removed one)
                cur.execute(
                    "INSERT INTO closures(map_id, keyframe_id, matched_id, relative_pose, information,"
                    " yaw_deg, verified_overlap, fitness_rmse_m, similarity, created_at)"
                    " SELECT ?, ?, ?, ?, ?, ?, ?, ?, ?, ? WHERE"
                    " (SELECT COUNT(*) FROM keyframes WHERE map_id = ? AND id IN (?, ?)) = 2",
                    (map_id, c.keyframe_id, c.matched_id, np.asarray(c.relative_pose, dtype="<f8").tobytes(),
                     np.asarray(c.information, dtype="<f8").tobytes(), c.yaw_deg, c.verified_overlap,
                     c.fitness_rmse_m, c.similarity, now, map_id, c.keyframe_id, c.matched_id))
                if cur.rowcount:
                    ids.append(int(cur.lastrowid))
            marks = ",".join("?" * len(ids))
            rows = self._all(f"SELECT {_CLOSURE_COLS} FROM closures WHERE id IN ({marks}) ORDER BY id",
                             tuple(ids)) if ids else []
        return [_closure(r) for r in rows]

    def list_closures(self, map_id: int, after_id: int, limit: int) -> list[ClosureRecord]:
        rows = self._all(f"SELECT {_CLOSURE_COLS} FROM closures WHERE map_id = ? AND id > ? ORDER BY id "
                         "LIMIT ?", (map_id, after_id, limit))
        return [_closure(r) for r in rows]

    # ------------------------------------------------------------------ api keys
    def add_api_key(self, name: str, role: str, key_hash: str) -> ApiKeyRecord:
        with self._tx() as cur:
            cur.execute("INSERT INTO api_keys(name, role, key_hash, created_at) VALUES (?, ?, ?, ?)",
                        (name, role, key_hash, time.time()))
            key_id = int(cur.lastrowid)
        row = self._one("SELECT * FROM api_keys WHERE id = ?", (key_id,))
        return _key(row)

    def find_api_key(self, key_hash: str) -> ApiKeyRecord | None:
        row = self._one("SELECT * FROM api_keys WHERE key_hash = ?", (key_hash,))
        return _key(row) if row else None

    def list_api_keys(self) -> list[ApiKeyRecord]:
        return [_key(r) for r in self._all("SELECT * FROM api_keys ORDER BY id")]

    def delete_api_key(self, key_id: int) -> bool:
        with self._tx() as cur:
            row = cur.execute("SELECT role FROM api_keys WHERE id = ?", (key_id,)).fetchone()
            if row is None:
                return False
            if row[0] == "admin" and cur.execute(
                    "SELECT COUNT(*) FROM api_keys WHERE role = 'admin'").fetchone()[0] <= 1:
                raise LastAdminKey(f"key {key_id} is the only admin key")
            cur.execute("DELETE FROM api_keys WHERE id = ?", (key_id,))
            return True

    def close(self) -> None:
        with self._lock:
            self._db.close()


def _private_file(path: Path) -> None:
    """Create the store's folders (0700) and file (0600), and hold an existing file and its side files to
    0600. Folders that exist already are left as they are (the data dir may be a shared mount point)."""
    missing = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
    for folder in reversed(missing):
        folder.mkdir(mode=PRIVATE_DIR_MODE, exist_ok=True)
        os.chmod(folder, PRIVATE_DIR_MODE)  # mkdir's mode is filtered by the umask
    os.close(os.open(path, os.O_RDWR | os.O_CREAT, PRIVATE_FILE_MODE))
    for file in (path, *(path.with_name(path.name + s) for s in SIDE_FILES)):
        if file.exists():
            os.chmod(file, PRIVATE_FILE_MODE)


class _Transaction:
    """``BEGIN IMMEDIATE`` ... ``COMMIT`` (or ``ROLLBACK`` on any exception) under the store's lock."""

    def __init__(self, db: sqlite3.Connection, lock: threading.RLock) -> None:
        self._db = db
        self._lock = lock

    def __enter__(self) -> sqlite3.Cursor:
        self._lock.acquire()
        try:
            self._db.execute("BEGIN IMMEDIATE")
        except BaseException:
            self._lock.release()
            raise
        return self._db.cursor()

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        try:
            self._db.execute("ROLLBACK" if exc_type is not None else "COMMIT")
        finally:
            self._lock.release()
