"""The PostgreSQL store of record, for several replicas sharing one database (``CCTNET_DATABASE_URL``).

The same rows as the SQLite store (service/store/sqlite.py), in the same encodings: poses, descriptors and
ring keys as little-endian float arrays, tags and metadata as JSON text, compressed blobs as ``bytea``.
Ids come from identity columns, so they are global across replicas and never reused.

Every write that changes what a replica's FAISS indexes hold (keyframes added or deleted, a map created,
imported, re-embedded or deleted) also appends a row to ``changes`` in the same transaction and sends a
``NOTIFY``, which PostgreSQL delivers on commit; replicas follow that log (service/feed.py). The change row
is inserted last, under a transaction-scoped advisory lock held to the commit, so sequence numbers are
handed out in commit order: a follower that has read up to ``seq`` can never later find a smaller one
committed (a plain sequence would let a slow transaction commit an older number after a newer one).

Migrations run at start-up in one transaction under another advisory lock, so replicas that start at the
same moment apply each migration exactly once (DDL is transactional in PostgreSQL).

psycopg is imported here only; this module is imported only when a PostgreSQL URL is configured.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import psycopg
from psycopg import sql
from psycopg_pool import ConnectionPool

from service.store.base import (
    ApiKeyRecord,
    Change,
    ChangeFeed,
    ChangeKind,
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

ITER_CHUNK = 512
NOTIFY_CHANNEL = "cctnet_changes"
# pg_advisory_xact_lock keys (any fixed 64-bit numbers, unique to this schema)
MIGRATION_LOCK = 0x63637401
FEED_LOCK = 0x63637402

# (version, statements). Append only: a released migration is never edited.
MIGRATIONS: tuple[tuple[int, str], ...] = (
    (1, """
CREATE TABLE maps (
    id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name TEXT COLLATE "C" NOT NULL UNIQUE,
    geometry TEXT NOT NULL,
    index_kind TEXT NOT NULL,
    description TEXT NOT NULL,
    keep_range_images BOOLEAN NOT NULL,
    created_at DOUBLE PRECISION NOT NULL,
    model_checksum TEXT NOT NULL,
    store_column_features BOOLEAN NOT NULL DEFAULT TRUE
);
CREATE TABLE keyframes (
    id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    map_id BIGINT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    pose BYTEA NOT NULL,
    timestamp DOUBLE PRECISION NOT NULL,
    robot_id TEXT NOT NULL,
    session_id TEXT NOT NULL,
    tags TEXT NOT NULL,
    metadata TEXT NOT NULL,
    descriptor BYTEA NOT NULL,
    column_features BYTEA NOT NULL,
    range_image BYTEA,
    created_at DOUBLE PRECISION NOT NULL,
    model_checksum TEXT NOT NULL,
    ring_key BYTEA
);
CREATE INDEX keyframes_map ON keyframes(map_id, id);
CREATE TABLE api_keys (
    id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    name TEXT NOT NULL,
    role TEXT NOT NULL,
    key_hash TEXT NOT NULL UNIQUE,
    created_at DOUBLE PRECISION NOT NULL
);
CREATE TABLE changes (
    seq BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    kind TEXT NOT NULL,
    map_id BIGINT NOT NULL,
    map_name TEXT NOT NULL,
    keyframe_ids BIGINT[] NOT NULL DEFAULT '{}',
    created_at DOUBLE PRECISION NOT NULL
);
"""),
    (2, """
CREATE TABLE feed_state (
    id INTEGER PRIMARY KEY CHECK (id = 1),
    pruned_through BIGINT NOT NULL
);
INSERT INTO feed_state(id, pruned_through) VALUES (1, 0);
CREATE INDEX changes_created ON changes(created_at);
"""),
    (3, """
CREATE TABLE closures (
    id BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    map_id BIGINT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
    keyframe_id BIGINT NOT NULL REFERENCES keyframes(id) ON DELETE CASCADE,
    matched_id BIGINT NOT NULL REFERENCES keyframes(id) ON DELETE CASCADE,
    relative_pose BYTEA NOT NULL,
    information BYTEA NOT NULL,
    yaw_deg DOUBLE PRECISION NOT NULL,
    verified_overlap DOUBLE PRECISION NOT NULL,
    fitness_rmse_m DOUBLE PRECISION,
    similarity DOUBLE PRECISION NOT NULL,
    created_at DOUBLE PRECISION NOT NULL
);
CREATE INDEX closures_map ON closures(map_id, id);
CREATE INDEX closures_keyframe ON closures(keyframe_id);
CREATE INDEX closures_matched ON closures(matched_id);
"""),
)

_MAP_COLS = ("id, name, geometry, index_kind, description, keep_range_images, created_at, model_checksum, "
             "store_column_features")
_KF_COLS = ("id, map_id, pose, timestamp, robot_id, session_id, tags, metadata, descriptor, created_at, "
            "range_image IS NOT NULL, model_checksum, ring_key")
_KEY_COLS = "id, name, role, key_hash, created_at"
_CLOSURE_COLS = ("id, map_id, keyframe_id, matched_id, relative_pose, information, yaw_deg, "
                 "verified_overlap, fitness_rmse_m, similarity, created_at")


def _map(row: tuple[Any, ...]) -> MapRecord:
    return MapRecord(id=int(row[0]), name=row[1], geometry=json.loads(row[2]), index_kind=row[3],
                     description=row[4], keep_range_images=bool(row[5]), created_at=float(row[6]),
                     model_checksum=row[7], store_column_features=bool(row[8]))


def _kf(row: tuple[Any, ...]) -> KeyframeRecord:
    return KeyframeRecord(
        id=int(row[0]), map_id=int(row[1]), pose=np.frombuffer(row[2], dtype="<f8").reshape(4, 4).copy(),
        timestamp=float(row[3]), robot_id=row[4], session_id=row[5], tags=json.loads(row[6]),
        metadata=json.loads(row[7]), descriptor=np.frombuffer(row[8], dtype="<f4").copy(),
        created_at=float(row[9]), has_range_image=bool(row[10]), model_checksum=row[11],
        ring_key=None if row[12] is None else np.frombuffer(row[12], dtype="<f4").copy())


def _closure(row: tuple[Any, ...]) -> ClosureRecord:
    return ClosureRecord(
        id=int(row[0]), map_id=int(row[1]), keyframe_id=int(row[2]), matched_id=int(row[3]),
        relative_pose=np.frombuffer(row[4], dtype="<f8").reshape(4, 4).copy(),
        information=np.frombuffer(row[5], dtype="<f8").reshape(6, 6).copy(), yaw_deg=float(row[6]),
        verified_overlap=float(row[7]), fitness_rmse_m=None if row[8] is None else float(row[8]),
        similarity=float(row[9]), created_at=float(row[10]))


def _key(row: tuple[Any, ...]) -> ApiKeyRecord:
    return ApiKeyRecord(id=int(row[0]), name=row[1], role=row[2], key_hash=row[3], created_at=float(row[4]))


def _blob(data: bytes | memoryview | None) -> bytes | None:
    return None if data is None else bytes(data)


def migrate(conn: psycopg.Connection) -> list[int]:
    """Apply the migrations this database lacks, in one transaction under an advisory lock; returns the
    versions applied (empty when another replica got there first)."""
    with conn.transaction():
        conn.execute("SELECT pg_advisory_xact_lock(%s)", (MIGRATION_LOCK,))
        conn.execute("CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, "
                     "applied_at DOUBLE PRECISION NOT NULL)")
        done = {row[0] for row in conn.execute("SELECT version FROM schema_migrations")}
        applied = []
        for version, statements in MIGRATIONS:
            if version in done:
                continue
            conn.execute(statements)
            conn.execute("INSERT INTO schema_migrations(version, applied_at) VALUES (%s, %s)",
                         (version, time.time()))
            applied.append(version)
    return applied


def _log_change(cur: psycopg.Cursor, kind: ChangeKind, map_id: int, map_name: str,
                keyframe_ids: Sequence[int] = ()) -> int:
    """Append to the change log, last thing in the transaction (see the module docstring), and NOTIFY."""
    cur.execute("SELECT pg_advisory_xact_lock(%s)", (FEED_LOCK,))
    cur.execute("INSERT INTO changes(kind, map_id, map_name, keyframe_ids, created_at) "
                "VALUES (%s, %s, %s, %s, %s) RETURNING seq",
                (kind.value, map_id, map_name, [int(i) for i in keyframe_ids], time.time()))
    seq = int(cur.fetchone()[0])
    cur.execute("SELECT pg_notify(%s, %s)", (NOTIFY_CHANNEL, str(seq)))
    return seq


class PostgresMapStore(MapStore):
    """Thread-safe: each call takes a connection from the pool for one transaction."""

    def __init__(self, url: str, min_connections: int = 1, max_connections: int = 8,
                 connect_timeout_s: float = 30.0) -> None:
        self._url = url
        # check: a connection the server dropped (restart, failover, idle timeout) is replaced before a
        # call gets it, at the cost of one round trip per call
        self._pool = ConnectionPool(url, min_size=min_connections, max_size=max_connections, open=False,
                                    timeout=connect_timeout_s, name="cctnet-store",
                                    check=ConnectionPool.check_connection)
        self._pool.open(wait=True, timeout=connect_timeout_s)
        try:
            with self._pool.connection() as conn:
                migrate(conn)
        except BaseException:
            self._pool.close()
            raise

    # ------------------------------------------------------------------ plumbing
    def _one(self, query: str, args: Sequence[Any] = ()) -> tuple[Any, ...] | None:
        with self._pool.connection() as conn:
            return conn.execute(query, args).fetchone()

    def _all(self, query: str, args: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._pool.connection() as conn:
            return conn.execute(query, args).fetchall()

    # ------------------------------------------------------------------ maps
    def create_map(self, name: str, geometry: dict[str, Any], index_kind: str, description: str,
                   keep_range_images: bool, model_checksum: str,
                   store_column_features: bool = True,
                   keyframes: Sequence[NewKeyframe] = (),
                   closures: Sequence[NewClosure] = ()) -> MapRecord:
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            try:
                cur.execute(
                    f"INSERT INTO maps(name, geometry, index_kind, description, keep_range_images, "
                    f"created_at, model_checksum, store_column_features) "
                    f"VALUES (%s, %s, %s, %s, %s, %s, %s, %s) RETURNING {_MAP_COLS}",
                    (name, json.dumps(geometry), index_kind, description, bool(keep_range_images),
                     time.time(), model_checksum, bool(store_column_features)))
            except psycopg.errors.UniqueViolation as exc:
                raise MapExists(f"a map named {name!r} exists") from exc
            record = _map(cur.fetchone())
            ids = self._insert_keyframes(cur, record.id, keyframes)
            now = time.time()
            for c in closures:  # keyframe_id / matched_id are row indices into ``keyframes`` (base.py)
                if not (0 <= c.keyframe_id < len(ids) and 0 <= c.matched_id < len(ids)):
                    raise ValueError(f"closure of keyframes {c.keyframe_id} and {c.matched_id}: indices into "
                                     f"{len(ids)} keyframes")
                _insert_closure(cur, record.id, ids[c.keyframe_id], ids[c.matched_id], c, now)
            _log_change(cur, ChangeKind.MAP_IMPORTED if keyframes else ChangeKind.MAP_CREATED, record.id,
                        record.name, ids)
        return record

    def get_map(self, name: str) -> MapRecord | None:
        row = self._one(f"SELECT {_MAP_COLS} FROM maps WHERE name = %s", (name,))
        return _map(row) if row else None

    def list_maps(self, after: str | None, limit: int) -> list[MapRecord]:
        rows = self._all(f"SELECT {_MAP_COLS} FROM maps WHERE name > %s ORDER BY name LIMIT %s",
                         (after or "", limit))
        return [_map(r) for r in rows]

    def delete_map(self, map_id: int) -> None:
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            cur.execute("DELETE FROM maps WHERE id = %s RETURNING name", (map_id,))  # keyframes cascade
            row = cur.fetchone()
            if row is not None:
                _log_change(cur, ChangeKind.MAP_DELETED, map_id, row[0])

    def map_stats(self, map_id: int) -> tuple[int, int]:
        row = self._one(
            "SELECT COUNT(*), COALESCE(SUM(octet_length(descriptor) + octet_length(column_features) + "
            "COALESCE(octet_length(range_image), 0) + octet_length(pose) + octet_length(metadata) + "
            "octet_length(tags)), 0) FROM keyframes WHERE map_id = %s", (map_id,))
        return (int(row[0]), int(row[1])) if row else (0, 0)

    # ------------------------------------------------------------------ keyframes
    def add_keyframes(self, map_id: int, frames: list[NewKeyframe]) -> list[KeyframeRecord]:
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            # FOR SHARE: a concurrent delete of the map waits for this transaction (and then removes these
            # rows with the map, its change logged after this one).
            cur.execute("SELECT name FROM maps WHERE id = %s FOR SHARE", (map_id,))
            row = cur.fetchone()
            if row is None:
                raise MapGone(f"map {map_id} no longer exists")
            ids = self._insert_keyframes(cur, map_id, frames)
            cur.execute(f"SELECT {_KF_COLS} FROM keyframes WHERE id = ANY(%s) ORDER BY id", (ids,))
            found = [_kf(r) for r in cur.fetchall()]
            if ids:
                _log_change(cur, ChangeKind.KEYFRAMES_ADDED, map_id, row[0], ids)
        return found

    @staticmethod
    def _insert_keyframes(cur: psycopg.Cursor, map_id: int, frames: Sequence[NewKeyframe]) -> list[int]:
        if not frames:
            return []
        now = time.time()
        rows = [(map_id, np.asarray(f.pose, dtype="<f8").tobytes(), f.timestamp, f.robot_id, f.session_id,
                 json.dumps(f.tags), json.dumps(f.metadata), np.asarray(f.descriptor, dtype="<f4").tobytes(),
                 f.column_features, f.range_image, now, f.model_checksum,
                 None if f.ring_key is None else np.asarray(f.ring_key, dtype="<f4").tobytes())
                for f in frames]
        cur.executemany(
            "INSERT INTO keyframes(map_id, pose, timestamp, robot_id, session_id, tags, metadata,"
            " descriptor, column_features, range_image, created_at, model_checksum, ring_key)"
            " VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s, %s) RETURNING id", rows, returning=True)
        ids = []
        while True:  # one result set per row, in list order
            ids.append(int(cur.fetchone()[0]))
            if not cur.nextset():
                break
        return ids

    def get_keyframe(self, map_id: int, keyframe_id: int) -> KeyframeRecord | None:
        row = self._one(f"SELECT {_KF_COLS} FROM keyframes WHERE map_id = %s AND id = %s",
                        (map_id, keyframe_id))
        return _kf(row) if row else None

    def get_keyframes(self, map_id: int, ids: list[int]) -> dict[int, KeyframeRecord]:
        out: dict[int, KeyframeRecord] = {}
        for start in range(0, len(ids), ITER_CHUNK):
            chunk = [int(i) for i in ids[start:start + ITER_CHUNK]]
            for row in self._all(f"SELECT {_KF_COLS} FROM keyframes WHERE map_id = %s AND id = ANY(%s)",
                                 (map_id, chunk)):
                rec = _kf(row)
                out[rec.id] = rec
        return out

    def list_keyframes(self, map_id: int, after_id: int, limit: int) -> list[KeyframeRecord]:
        rows = self._all(f"SELECT {_KF_COLS} FROM keyframes WHERE map_id = %s AND id > %s ORDER BY id "
                         "LIMIT %s", (map_id, after_id, limit))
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
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            cur.execute("DELETE FROM keyframes k USING maps m WHERE k.map_id = %s AND k.id = %s "
                        "AND m.id = k.map_id RETURNING m.name", (map_id, keyframe_id))
            row = cur.fetchone()
            if row is None:
                return False
            _log_change(cur, ChangeKind.KEYFRAME_DELETED, map_id, row[0], [keyframe_id])
            return True

    def get_column_features(self, ids: list[int]) -> dict[int, bytes]:
        out: dict[int, bytes] = {}
        for start in range(0, len(ids), ITER_CHUNK):
            chunk = [int(i) for i in ids[start:start + ITER_CHUNK]]
            for kid, blob in self._all("SELECT id, column_features FROM keyframes WHERE id = ANY(%s)",
                                       (chunk,)):
                out[int(kid)] = bytes(blob)
        return out

    def get_range_images(self, ids: list[int]) -> dict[int, bytes | None]:
        out: dict[int, bytes | None] = {}
        for start in range(0, len(ids), ITER_CHUNK):
            chunk = [int(i) for i in ids[start:start + ITER_CHUNK]]
            for kid, blob in self._all("SELECT id, range_image FROM keyframes WHERE id = ANY(%s)", (chunk,)):
                out[int(kid)] = _blob(blob)
        return out

    def iter_range_images(self, map_id: int) -> Iterator[tuple[int, bytes | None]]:
        last = 0
        while True:
            rows = self._all("SELECT id, range_image FROM keyframes WHERE map_id = %s AND id > %s "
                             "ORDER BY id LIMIT %s", (map_id, last, ITER_CHUNK))
            if not rows:
                return
            for kid, blob in rows:
                yield int(kid), _blob(blob)
            last = int(rows[-1][0])

    def set_ring_keys(self, keys: dict[int, np.ndarray]) -> None:
        if not keys:
            return
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            cur.executemany("UPDATE keyframes SET ring_key = %s WHERE id = %s",
                            [(np.asarray(key, dtype="<f4").tobytes(), int(kid)) for kid, key in keys.items()])

    def update_embeddings(self, map_id: int, rows: list[Embedding], model_checksum: str) -> None:
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            if rows:
                cur.executemany("UPDATE keyframes SET descriptor = %s, column_features = %s, "
                                "model_checksum = %s WHERE map_id = %s AND id = %s",
                                [(np.asarray(e.descriptor, dtype="<f4").tobytes(), e.column_features,
                                  model_checksum, map_id, e.keyframe_id) for e in rows])
            cur.execute("UPDATE maps SET model_checksum = %s WHERE id = %s RETURNING name",
                        (model_checksum, map_id))
            row = cur.fetchone()
            if row is not None:
                _log_change(cur, ChangeKind.MAP_REEMBEDDED, map_id, row[0])

    def snapshot_rows(self, map_id: int) -> MapSnapshotRows:
        # One consistent view: every read below sees the same snapshot of the database.
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            cur.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ")
            cur.execute(f"SELECT {_MAP_COLS} FROM maps WHERE id = %s", (map_id,))
            row = cur.fetchone()
            if row is None:
                raise KeyError(map_id)
            cur.execute(f"SELECT {_KF_COLS}, column_features, range_image FROM keyframes WHERE map_id = %s "
                        "ORDER BY id", (map_id,))
            frames = [(_kf(r[:13]), bytes(r[13]), _blob(r[14])) for r in cur]
        return MapSnapshotRows(map=_map(row), keyframes=frames)

    # ------------------------------------------------------------------ loop closures
    def add_closures(self, map_id: int, closures: list[NewClosure]) -> list[ClosureRecord]:
        """Not in the change feed: closures are records of the store, no replica's index holds them."""
        now = time.time()
        out = []
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            for c in closures:
                # both keyframes must still be in this map; FOR SHARE keeps a concurrent delete of either
                # from slipping between this check and the insert (the foreign keys would refuse it)
                cur.execute("SELECT COUNT(*) FROM (SELECT 1 FROM keyframes WHERE map_id = %s "
                            "AND id IN (%s, %s) FOR SHARE) k", (map_id, c.keyframe_id, c.matched_id))
                if cur.fetchone()[0] != 2:
                    continue
                out.append(_insert_closure(cur, map_id, c.keyframe_id, c.matched_id, c, now))
        return out

    def list_closures(self, map_id: int, after_id: int, limit: int) -> list[ClosureRecord]:
        rows = self._all(f"SELECT {_CLOSURE_COLS} FROM closures WHERE map_id = %s AND id > %s ORDER BY id "
                         "LIMIT %s", (map_id, after_id, limit))
        return [_closure(r) for r in rows]

    # ------------------------------------------------------------------ api keys
    def add_api_key(self, name: str, role: str, key_hash: str) -> ApiKeyRecord:
        with self._pool.connection() as conn:
            row = conn.execute(f"INSERT INTO api_keys(name, role, key_hash, created_at) "
                               f"VALUES (%s, %s, %s, %s) RETURNING {_KEY_COLS}",
                               (name, role, key_hash, time.time())).fetchone()
        return _key(row)

    def find_api_key(self, key_hash: str) -> ApiKeyRecord | None:
        row = self._one(f"SELECT {_KEY_COLS} FROM api_keys WHERE key_hash = %s", (key_hash,))
        return _key(row) if row else None

    def list_api_keys(self) -> list[ApiKeyRecord]:
        return [_key(r) for r in self._all(f"SELECT {_KEY_COLS} FROM api_keys ORDER BY id")]

    def delete_api_key(self, key_id: int) -> bool:
        with self._pool.connection() as conn, conn.transaction(), conn.cursor() as cur:
            # Lock every admin row first: two concurrent deletes of the last two admin keys are serialised
            # here, so the second one counts what the first left.
            cur.execute("SELECT id FROM api_keys WHERE role = 'admin' ORDER BY id FOR UPDATE")
            admins = {int(r[0]) for r in cur.fetchall()}
            cur.execute("SELECT role FROM api_keys WHERE id = %s", (key_id,))
            row = cur.fetchone()
            if row is None:
                return False
            if row[0] == "admin" and admins <= {key_id}:
                raise LastAdminKey(f"key {key_id} is the only admin key")
            cur.execute("DELETE FROM api_keys WHERE id = %s", (key_id,))
            return True

    # ------------------------------------------------------------------ change feed
    def open_change_feed(self) -> PostgresChangeFeed:
        return PostgresChangeFeed(self._url, self._pool)

    def close(self) -> None:
        self._pool.close()


class PostgresChangeFeed(ChangeFeed):
    """The change log read through the store's pool, woken by LISTEN on a connection of its own."""

    def __init__(self, url: str, pool: ConnectionPool) -> None:
        self._url = url
        self._pool = pool
        self._listener: psycopg.Connection | None = None

    def head(self) -> int:
        with self._pool.connection() as conn:
            return int(conn.execute("SELECT GREATEST(COALESCE(MAX(seq), 0), (SELECT pruned_through FROM "
                                    "feed_state)) FROM changes").fetchone()[0])

    def changes_after(self, seq: int, limit: int) -> list[Change]:
        with self._pool.connection() as conn:
            rows = conn.execute("SELECT seq, kind, map_id, map_name, keyframe_ids FROM changes "
                                "WHERE seq > %s ORDER BY seq LIMIT %s", (seq, limit)).fetchall()
        return [Change(seq=int(r[0]), kind=ChangeKind(r[1]), map_id=int(r[2]), map_name=r[3],
                       keyframe_ids=tuple(int(i) for i in r[4])) for r in rows]

    def pruned_through(self) -> int:
        with self._pool.connection() as conn:
            return int(conn.execute("SELECT pruned_through FROM feed_state").fetchone()[0])

    def prune(self, before: float) -> int:
        # By sequence number, not by time: what goes is always a prefix of the log, whatever the clocks of
        # the replicas that stamped the rows.
        with self._pool.connection() as conn, conn.transaction():
            last = conn.execute("SELECT MAX(seq) FROM changes WHERE created_at < %s", (before,)).fetchone()[0]
            if last is None:
                return 0
            removed = conn.execute("DELETE FROM changes WHERE seq <= %s", (last,)).rowcount
            conn.execute("UPDATE feed_state SET pruned_through = GREATEST(pruned_through, %s)", (last,))
        return int(removed)

    def wait(self, timeout_s: float) -> bool:
        """Block until a notification arrives (True) or ``timeout_s`` passes (False). The first call opens
        the LISTEN connection; a broken one raises (psycopg.OperationalError) and is reopened next time."""
        if self._listener is None or self._listener.closed:
            self._listener = psycopg.connect(self._url, autocommit=True)
            self._listener.execute(sql.SQL("LISTEN {}").format(sql.Identifier(NOTIFY_CHANNEL)))
            return True  # changes may have been committed before LISTEN took effect: read them now
        try:
            return any(True for _ in self._listener.notifies(timeout=timeout_s, stop_after=1))
        except psycopg.Error:
            self._listener.close()
            raise

    def close(self) -> None:
        if self._listener is not None:
            self._listener.close()


def _insert_closure(cur: psycopg.Cursor, map_id: int, keyframe_id: int, matched_id: int, c: NewClosure,
                    now: float) -> ClosureRecord:
    """Insert ``c`` between the two keyframe ids (``c``'s own ids are ignored)."""
    cur.execute(
        f"INSERT INTO closures(map_id, keyframe_id, matched_id, relative_pose, information,"
        f" yaw_deg, verified_overlap, fitness_rmse_m, similarity, created_at)"
        f" VALUES (%s, %s, %s, %s, %s, %s, %s, %s, %s, %s) RETURNING {_CLOSURE_COLS}",
        (map_id, keyframe_id, matched_id, np.asarray(c.relative_pose, dtype="<f8").tobytes(),
         np.asarray(c.information, dtype="<f8").tobytes(), c.yaw_deg, c.verified_overlap,
         c.fitness_rmse_m, c.similarity, now))
    return _closure(cur.fetchone())
