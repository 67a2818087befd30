"""The store the settings ask for: PostgreSQL when ``CCTNET_DATABASE_URL`` is set, else SQLite in data_dir."""

from __future__ import annotations

from service.config import Settings
from service.store.base import MapStore


def open_store(settings: Settings) -> MapStore:
    if settings.database_url:
        try:
            from service.store.postgres import PostgresMapStore
        except ImportError as exc:  # psycopg is the optional `postgres` extra
            raise RuntimeError("CCTNET_DATABASE_URL needs psycopg: pip install 'cctnet-service[postgres]'"
                               ) from exc
        return PostgresMapStore(settings.database_url, settings.database_pool_min,
                                settings.database_pool_max, settings.database_connect_timeout_s)
    from service.store.sqlite import SqliteMapStore

    return SqliteMapStore(settings.db_path)
