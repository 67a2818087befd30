"""``ServiceState``: what the routers reach through ``request.app.state.service`` (service/api/deps.py).

Filled by the app's lifespan (service/app.py); the service's modules take it as their first argument.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from service.config import Settings
from service.metrics import Metrics


@dataclass
class ServiceState:
    """What the routers reach through ``request.app.state.service``."""

    settings: Settings
    metrics: Metrics
    store: Any = None  # service.store.MapStore
    model: Any = None  # model.checkpoint.LoadedModel
    encoder: Any = None  # service.encoder.BatchEncoder
    indexes: Any = None  # service.index.IndexRegistry
    follower: Any = None  # service.feed.FeedFollower, with a store shared between replicas (PostgreSQL)
    ready: bool = False

    def caught_up(self) -> bool:
        """Whether this replica's indexes hold every write the store had a moment ago: always, for a store
        that no one else writes (SQLite); with a shared one, while its change feed is followed."""
        return self.follower is None or self.follower.caught_up()
