"""A throw-away PostgreSQL database per test run, on the server these machines run (127.0.0.1:5432, trust
auth). ``CCTNET_TEST_POSTGRES_URL`` points at another server's maintenance database. Where no server answers,
or psycopg is not installed, ``postgres_or_skip`` skips with the reason."""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

ADMIN_URL = os.environ.get("CCTNET_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/postgres")
CONNECT_TIMEOUT_S = 3


def _with_database(url: str, name: str) -> str:
    base, _, _ = url.rpartition("/")
    return f"{base}/{name}"


def postgres_or_skip() -> None:
    """Skip the calling test unless psycopg is installed and the server at ADMIN_URL answers."""
    try:
        import psycopg
    except ImportError:
        pytest.skip("psycopg is not installed (pip install -e '.[postgres]')")
    try:
        psycopg.connect(ADMIN_URL, connect_timeout=CONNECT_TIMEOUT_S).close()
    except psycopg.OperationalError as exc:
        pytest.skip(f"no PostgreSQL server at {ADMIN_URL} ({str(exc).strip().splitlines()[0]})")


@contextmanager
def fresh_database(label: str = "t") -> Iterator[str]:
    """Create a uniquely named database, yield its URL, then drop it (closing whatever is still connected)."""
    import psycopg
    from psycopg import sql

    postgres_or_skip()
    name = f"cctnet_{label}_{os.getpid()}_{uuid.uuid4().hex[:10]}"
    with psycopg.connect(ADMIN_URL, autocommit=True, connect_timeout=CONNECT_TIMEOUT_S) as admin:
        admin.execute(sql.SQL("CREATE DATABASE {}").format(sql.Identifier(name)))
    try:
        yield _with_database(ADMIN_URL, name)
    finally:
        with psycopg.connect(ADMIN_URL, autocommit=True, connect_timeout=CONNECT_TIMEOUT_S) as admin:
            admin.execute(sql.SQL("DROP DATABASE IF EXISTS {} WITH (FORCE)").format(sql.Identifier(name)))
