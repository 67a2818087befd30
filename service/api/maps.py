"""Maps: create, list, get (with stats), delete, re-embed."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response
from starlette.concurrency import run_in_threadpool

from service import indexing, maps, reembed
from service.api.deps import AdminAccess, ReadAccess, State, WriteAccess, errors
from service.api.pagination import decode_cursor, encode_cursor
from service.errors import ApiError
from service.schemas import MapCreate, MapList, MapPublic, ReembedOut
from service.store.base import MapExists

router = APIRouter(prefix="/v1/maps", tags=["maps"])


@router.post("", operation_id="create_map", status_code=201, response_model=MapPublic,
             responses=errors(400, 404, 409, 422))
async def create_map(body: MapCreate, state: State, _: WriteAccess) -> MapPublic:
    """Create an empty map. The sensor geometry (a preset, explicit geometry, or by default the model's own)
    is projected as given when it makes range images of the model's input size, else resampled onto the
    model's rows (by elevation) and columns; 422 ``geometry_mismatch`` when it sees none of them. 404
    ``map_not_found`` when an admin deleted the new map before this request finished."""
    spec = maps.spec_from(body.sensor, body.geometry, state.model.spec)
    maps.check_geometry(state, spec)
    try:
        record = await run_in_threadpool(state.store.create_map, body.name, spec.to_dict(), body.index_kind,
                                         body.description, body.keep_range_images, state.model.checksum,
                                         body.store_column_features)
    except MapExists as exc:
        raise ApiError(409, "map_exists", f"a map named {body.name!r} exists") from exc
    indexing.index_new_map(state, record)
    return maps.map_public(state, record)


@router.get("", operation_id="list_maps", response_model=MapList, responses=errors(400))
async def list_maps(state: State, _: ReadAccess, cursor: str | None = None,
                    limit: Annotated[int, Query(gt=0)] = 50) -> MapList:
    """Maps by name, ``limit`` per page; follow ``next_cursor``."""
    limit = min(limit, state.settings.max_page)
    page = state.store.list_maps(decode_cursor("map", cursor), limit + 1)
    more = len(page) > limit
    page = page[:limit]
    return MapList(items=[maps.map_public(state, r) for r in page],
                   next_cursor=encode_cursor("map", page[-1].name) if more else None)


@router.get("/{map_name}", operation_id="get_map", response_model=MapPublic, responses=errors(404))
async def get_map(map_name: str, state: State, _: ReadAccess) -> MapPublic:
    return maps.map_public(state, maps.get_map(state, map_name))


@router.delete("/{map_name}", operation_id="delete_map", status_code=204, responses=errors(404))
async def delete_map(map_name: str, state: State, _: AdminAccess) -> Response:
    """Delete the map and all its keyframes (admin)."""
    record = maps.get_map(state, map_name)
    await run_in_threadpool(state.store.delete_map, record.id)
    state.indexes.drop(record.id)
    state.metrics.keyframes.remove(record.name)
    return Response(status_code=204)


@router.post("/{map_name}/reembed", operation_id="reembed_map", response_model=ReembedOut,
             responses=errors(404, 409, 422))
async def reembed_map(map_name: str, state: State, _: AdminAccess) -> ReembedOut:
    """Recompute every descriptor with the loaded model from the stored range images (admin); one transaction.
    409 ``range_images_missing`` when the map did not keep them."""
    record = maps.get_map(state, map_name)
    count = await reembed.reembed(state, record)
    return ReembedOut(map=record.name, reembedded=count, model_checksum=state.model.checksum)
