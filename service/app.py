"""``create_app(settings)``: the FastAPI application. The lifespan loads the model, opens the store,
rebuilds every map's FAISS index from it and, when the store is shared by several replicas (PostgreSQL),
follows its change feed (service/feed.py); the routers in service/api/ do the rest."""

from __future__ import annotations

import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request, Response

from service.config import Settings
from service.errors import install_error_handlers
from service.metrics import Metrics
from service.state import ServiceState

log = logging.getLogger("cctnet.service")

API_TITLE = "CCTNet place recognition"
API_VERSION = "1.0.0"


class ModelFileMissing(FileNotFoundError):
    """The configured checkpoint does not exist."""


def load_state(state: ServiceState) -> None:
    """Open the store, load the model, start the encoder, rebuild the indexes (blocking)."""
    from model.checkpoint import load_model
    from service.encoder import BatchEncoder
    from service.index import IndexRegistry
    from service.indexing import index_all
    from service.store.open import open_store

    settings = state.settings
    if not settings.model_path.is_file():
        raise ModelFileMissing(f"model checkpoint not found: {settings.model_path} "
                               "(set CCTNET_MODEL_PATH or pass --model)")
    state.model = load_model(settings.model_path)
    state.store = open_store(settings)
    runner: Any = state.model
    if settings.encoder_backend == "onnx":
        from model.onnx_encoder import OnnxEncoder

        runner = OnnxEncoder(state.model, settings.torch_threads, memory_arena=settings.onnx_memory_arena,
                             memory_pattern=settings.onnx_memory_pattern)
    state.encoder = BatchEncoder(runner, settings.batch_max_size, settings.batch_max_wait_ms / 1000.0,
                                 on_batch=state.metrics.batch_size.observe, threads=settings.torch_threads)
    state.encoder.start()
    state.indexes = IndexRegistry(int(state.model.config.output_dim), settings.hnsw_m,
                                  settings.hnsw_ef_search, settings.bev_grid_cache_per_map,
                                  settings.bev_config().cells, settings.alignment_cache_per_map,
                                  settings.verification_cache_per_map)
    feed = state.store.open_change_feed()
    position = feed.head() if feed is not None else 0  # before the rebuild: see service/feed.py
    index_all(state)
    if feed is not None:
        from service.feed import FeedFollower

        state.follower = FeedFollower(state, feed, position)
        state.follower.catch_up()
        state.follower.start()
    state.ready = True


def close_state(state: ServiceState) -> None:
    state.ready = False
    if state.follower is not None:
        state.follower.stop()
    if state.encoder is not None:
        state.encoder.stop()
    if state.store is not None:
        state.store.close()


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app. Nothing heavy happens until the lifespan starts (so ``cctnet openapi`` is cheap)."""
    from service.api import closures, keyframes, keys, maps, query, snapshots, system
    from service.middleware import RequestGuard
    from service.openapi import build_openapi
    from service.viewer import mount_viewer

    settings = settings or Settings()
    settings.check()
    state = ServiceState(settings=settings, metrics=Metrics())

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        load_state(state)
        try:
            yield
        finally:
            close_state(state)

    app = FastAPI(title=API_TITLE, version=API_VERSION, lifespan=lifespan,
                  description="LiDAR place recognition: CCTNet descriptors in per-map FAISS indexes on a "
                              "durable store. Errors are JSON {code, detail}. See docs/api.md.")
    app.state.service = state
    install_error_handlers(app)
    app.openapi = lambda: build_openapi(app)  # type: ignore[method-assign]
    for router in (system.router, keys.router, maps.router, keyframes.router, query.router, closures.router,
                   snapshots.router):
        app.include_router(router)
    mount_viewer(app)  # the map viewer's static page at /ui (no key for the page; its API calls carry one)
    app.add_middleware(RequestGuard, state=state)  # key, quota and body limits before any body is read

    @app.middleware("http")
    async def _metrics(request: Request, call_next: Any) -> Response:
        start = time.perf_counter()
        response = await call_next(request)
        route = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        state.metrics.requests.labels(path, request.method, str(response.status_code)).inc()
        state.metrics.latency.labels(path, request.method).observe(time.perf_counter() - start)
        return response

    return app
