"""Loop closures of a map, as recorded by localize with add=true: list (cursor)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from service import closures, maps
from service.api.deps import ReadAccess, State, errors
from service.api.pagination import decode_id_cursor, encode_cursor
from service.schemas import ClosureList

router = APIRouter(prefix="/v1/maps/{map_name}/closures", tags=["closures"])


@router.get("", operation_id="list_closures", response_model=ClosureList, responses=errors(400, 404))
async def list_closures(map_name: str, state: State, _: ReadAccess, cursor: str | None = None,
                        limit: Annotated[int, Query(gt=0)] = 100) -> ClosureList:
    """Loop closures in the order they were recorded, ``limit`` per page; follow ``next_cursor``. One per
    accepted hit of a localize call with add=true; deleting either keyframe (or the map) deletes it."""
    record = maps.get_map(state, map_name)
    limit = min(limit, state.settings.max_page)
    page = state.store.list_closures(record.id, decode_id_cursor("lc", cursor), limit + 1)
    more = len(page) > limit
    page = page[:limit]
    return ClosureList(items=[closures.closure_public(record, c) for c in page],
                       next_cursor=encode_cursor("lc", page[-1].id) if more else None)
