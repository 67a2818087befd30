"""Loop closures of a map, as recorded by localize with add=true: list (cursor), or the whole map's closures
as a pose graph (g2o) or CSV through service/pose_graph.py."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query
from fastapi.responses import Response
from starlette.concurrency import run_in_threadpool

from service import closures, maps
from service.api.deps import ReadAccess, State, errors
from service.api.pagination import decode_id_cursor, encode_cursor
from service.errors import ApiError
from service.pose_graph import closures_csv, g2o_text
from service.schemas import ClosureList
from service.state import ServiceState
from service.store.base import ClosureRecord

router = APIRouter(prefix="/v1/maps/{map_name}/closures", tags=["closures"])

DEFAULT_LIMIT = 100
G2O_MEDIA_TYPE = "text/plain"  # g2o has no registered media type; it is plain text, one element a line
CSV_MEDIA_TYPE = "text/csv"
_TEXT = {"schema": {"type": "string"}}


@router.get("", operation_id="list_closures", response_model=ClosureList, responses={
    **errors(400, 404),
    200: {"content": {G2O_MEDIA_TYPE: _TEXT, CSV_MEDIA_TYPE: _TEXT},
          "description": "JSON (format=json), g2o text (format=g2o) or CSV (format=csv)"}})
async def list_closures(
        map_name: str, state: State, _: ReadAccess, cursor: str | None = None,
        limit: Annotated[int | None, Query(gt=0, description=f"JSON page size (default {DEFAULT_LIMIT}, at "
                                                             "most CCTNET_MAX_PAGE); json only")] = None,
        format: Annotated[Literal["json", "g2o", "csv"], Query(
            description="json: a page of ClosurePublic; g2o: every closure of the map as a 2-D pose graph "
                        f"({G2O_MEDIA_TYPE}); csv: every closure as a CSV ({CSV_MEDIA_TYPE})")] = "json",
) -> ClosureList | Response:
    """Loop closures in the order they were recorded, ``limit`` per page; follow ``next_cursor``. One per
    accepted hit of a localize call with add=true; deleting either keyframe (or the map) deletes it.

    ``format=g2o`` answers all of the map's closures at once as g2o text: a ``VERTEX_SE2`` per keyframe a
    closure names (its stored pose seen from above) and an ``EDGE_SE2`` per closure from the matched
    keyframe to the new one (the planar part of its information, service/pose_graph.py, unscaled);
    ``format=csv`` the same closures as service/pose_graph.py's CSV. Those hold the whole map, so they take
    no ``cursor`` or ``limit`` (400 ``not_paged``), and a map of more than CCTNET_MAX_POSE_GRAPH_CLOSURES
    closures answers 400 ``too_many_closures`` (page the JSON list instead)."""
    record = maps.get_map(state, map_name)
    if format != "json":
        if cursor is not None or limit is not None:
            raise ApiError(400, "not_paged", f"format={format} answers every closure of the map; cursor and "
                                             "limit page the JSON list only")
        cap = state.settings.max_pose_graph_closures
        found = await run_in_threadpool(closures.all_closures, state.store, record.id,
                                        state.settings.max_page, cap + 1)
        if len(found) > cap:
            raise ApiError(400, "too_many_closures", f"map {map_name!r} has more than {cap} closures, the "
                                                     f"most one format={format} answer holds "
                                                     "(CCTNET_MAX_POSE_GRAPH_CLOSURES); page the JSON list")
        body = await run_in_threadpool(_pose_graph_text, state, record.id, found, format)
        return Response(body, media_type=G2O_MEDIA_TYPE if format == "g2o" else CSV_MEDIA_TYPE, headers={
            "Content-Disposition": f'attachment; filename="{record.name}-closures.{format}"'})
    limit = min(limit or DEFAULT_LIMIT, state.settings.max_page)
    page = state.store.list_closures(record.id, decode_id_cursor("lc", cursor), limit + 1)
    more = len(page) > limit
    page = page[:limit]
    return ClosureList(items=[closures.closure_public(record, c) for c in page],
                       next_cursor=encode_cursor("lc", page[-1].id) if more else None)


def _pose_graph_text(state: ServiceState, map_id: int, found: list[ClosureRecord], fmt: str) -> str:
    """g2o or CSV text of ``found`` (CPU-bound: a pseudo-inverse per edge; run it in a thread)."""
    vertices, graph = closures.pose_graph_of(state.store, map_id, found)
    return g2o_text(vertices, [c.edge() for c in graph]) if fmt == "g2o" else closures_csv(graph)
