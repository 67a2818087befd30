"""Health, readiness, Prometheus metrics and model information."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.api.deps import AnyState, ReadAccess, State, errors
from service.schemas import HealthOut, LidarGeometry, ModelInfo, ReadyOut

router = APIRouter(tags=["system"])


@router.get("/healthz", operation_id="health", response_model=HealthOut)
async def health() -> HealthOut:
    """Liveness: the process answers. Open (no API key)."""
    return HealthOut()


@router.get("/readyz", operation_id="ready", response_model=ReadyOut, responses={503: {"model": ReadyOut}})
async def ready(response: Response, state: AnyState) -> ReadyOut:
    """Readiness: model loaded, indexes rebuilt and, with a store shared by replicas (PostgreSQL), the
    change feed caught up (``caught_up``; its position in ``feed_sequence``). Open (no API key); 503 until
    ready."""
    follower = state.follower
    position = follower.position if follower is not None else None
    caught_up = state.caught_up()
    if not state.ready or not caught_up:
        response.status_code = 503
        return ReadyOut(ready=False, model_loaded=state.model is not None,
                        maps=len(state.indexes.total()) if state.ready else 0, caught_up=caught_up,
                        feed_sequence=position)
    return ReadyOut(ready=True, model_loaded=True, maps=len(state.indexes.total()), caught_up=True,
                    feed_sequence=position)


@router.get("/metrics", operation_id="metrics", response_class=Response, responses=errors(),
            openapi_extra={"responses": {"200": {"content": {"text/plain": {"schema": {"type": "string"}}}}}})
async def metrics(state: State, _: ReadAccess) -> Response:
    """Prometheus text format: requests and latency per route, inference batch sizes, queue depth,
    keyframes per map. Needs the read role."""
    state.metrics.queue_depth.set(state.encoder.queue_depth)
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/model", operation_id="get_model", response_model=ModelInfo, responses=errors())
async def model_info(state: State, _: ReadAccess) -> ModelInfo:
    """The loaded checkpoint: name, version, sha256, input geometry, descriptor size."""
    m = state.model
    return ModelInfo(name=m.name, version=m.version, checksum=m.checksum, input_height=m.config.height,
                     input_width=m.config.width, descriptor_dim=m.config.output_dim,
                     geometry=LidarGeometry(**m.spec.to_dict()))
