"""Durable stores behind the ``MapStore`` interface."""

from service.store.base import MapStore
from service.store.sqlite import SqliteMapStore

__all__ = ["MapStore", "SqliteMapStore"]
