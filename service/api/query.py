"""Place queries, loop-closure localisation, and bare descriptors."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from service import closures, embedding, keyframes, maps
from service import search as place_search
from service.api.bodies import scan_endpoint
from service.api.deps import ReadAccess, State, WriteAccess, errors
from service.clock import Clock
from service.decode import parse_request
from service.schemas import DescriptorIn, DescriptorOut, LocalizeIn, LocalizeOut, QueryIn, QueryOut
from service.state import ServiceState

router = APIRouter(tags=["query"])
SCAN_ERRORS = errors(400, 404, 409, 413, 415, 422)


@router.post("/v1/maps/{map_name}/query", operation_id="query_map", response_model=QueryOut,
             responses=SCAN_ERRORS, openapi_extra=scan_endpoint(QueryIn))
async def query_map(map_name: str, request: Request, state: State, _: ReadAccess) -> QueryOut:
    """Top-k places for a scan, best first, after the filters; by default the descriptor's best candidates
    re-ranked by range-image alignment (``ranking`` says which order the hits are in). Read-only."""
    record, _meta, _query, found, clock = await _query_scan(map_name, request, state, QueryIn)
    return QueryOut(map=record.name, hits=found.hits, ranking=found.ranking, timings=clock.timings())


async def _query_scan(map_name: str, request: Request, state: ServiceState,
                      model: type[QueryIn] | type[LocalizeIn]
                      ) -> tuple[Any, Any, Any, place_search.SearchResult, Clock]:
    """Shared by query and localize: parse, embed, search (timed)."""
    record = maps.get_map(state, map_name)
    maps.require_current(state, record)
    meta, scans = await parse_request(request, model, state.settings)
    place_search.check_k(state, meta.k)
    clock = Clock()
    (query,) = await embedding.embed(state, maps.spec_of(record), scans, clock)
    stages: dict[str, float] = {}
    found = await place_search.search(state, record, query.image, query.descriptor, query.features, meta.k,
                                      meta.filters, meta.session_id, meta.timestamp, stages,
                                      rerank=meta.rerank, min_separation_m=meta.min_separation_m)
    clock.lap("search")
    place_search.charge_rerank(clock, stages)
    return record, meta, query, found, clock


@router.post("/v1/maps/{map_name}/localize", operation_id="localize", response_model=LocalizeOut,
             responses=SCAN_ERRORS, openapi_extra=scan_endpoint(LocalizeIn))
async def localize(map_name: str, request: Request, state: State, _: WriteAccess,
                   add: bool = True) -> LocalizeOut:
    """SLAM loop-closure mode: query with the scan (its session and time drive the session filters), then,
    with ``add=true``, add it as a keyframe, in one call. The query never sees the new keyframe. With
    ``add=true`` each accepted hit is recorded as a loop closure (``closures``; GET .../closures)."""
    record, meta, query, found, clock = await _query_scan(map_name, request, state, LocalizeIn)
    keyframe = None
    recorded = []
    if add:
        (added,) = await keyframes.add_keyframes(state, record, [meta], [query])
        keyframe = keyframes.keyframe_public(record, added)
        recorded = await closures.record_closures(state, record, added.id, found.hits)
    return LocalizeOut(map=record.name, hits=found.hits, ranking=found.ranking, keyframe=keyframe,
                       closures=[c.id for c in recorded], timings=clock.timings())


@router.post("/v1/descriptors", operation_id="describe_scan", response_model=DescriptorOut,
             responses=errors(400, 413, 415, 422), openapi_extra=scan_endpoint(DescriptorIn))
async def describe(request: Request, state: State, _: ReadAccess) -> DescriptorOut:
    """A scan's global descriptor, for clients with their own index. Projected with ``sensor``/``geometry``
    or the model's own sensor."""
    meta, scans = await parse_request(request, DescriptorIn, state.settings)
    spec = maps.spec_from(meta.sensor, meta.geometry, state.model.spec)
    maps.check_geometry(state, spec)
    clock = Clock()
    (emb,) = await embedding.embed(state, spec, scans, clock)
    return DescriptorOut(descriptor=[float(v) for v in emb.descriptor], dim=len(emb.descriptor),
                         model_checksum=state.model.checksum, timings=clock.timings())
