"""Keyframes of a map: add one or a batch, list (cursor), get, delete."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from service import codec, embedding, keyframes, maps
from service.api.bodies import scan_endpoint
from service.api.deps import ReadAccess, RowId, State, WriteAccess, errors
from service.api.pagination import decode_id_cursor, encode_cursor
from service.clock import Clock
from service.decode import parse_request
from service.errors import ApiError
from service.png import range_image_png
from service.schemas import (
    KeyframeBatchCreate,
    KeyframeBatchOut,
    KeyframeCreate,
    KeyframeList,
    KeyframePublic,
)

router = APIRouter(prefix="/v1/maps/{map_name}/keyframes", tags=["keyframes"])
SCAN_ERRORS = errors(400, 404, 409, 413, 415, 422)
PNG_MEDIA_TYPE = "image/png"


@router.post("", operation_id="add_keyframe", status_code=201, response_model=KeyframePublic,
             responses=SCAN_ERRORS, openapi_extra=scan_endpoint(KeyframeCreate))
async def add_keyframe(map_name: str, request: Request, state: State, _: WriteAccess) -> KeyframePublic:
    """Add one scan with its pose. Durable when answered."""
    record = maps.get_map(state, map_name)
    maps.require_current(state, record)
    meta, scans = await parse_request(request, KeyframeCreate, state.settings)
    clock = Clock()
    embedded = await embedding.embed(state, maps.spec_of(record), scans, clock)
    added = await keyframes.add_keyframes(state, record, [meta], embedded)
    return keyframes.keyframe_public(record, added[0])


@router.post("/batch", operation_id="add_keyframes", status_code=201, response_model=KeyframeBatchOut,
             responses=SCAN_ERRORS, openapi_extra=scan_endpoint(KeyframeBatchCreate, batch=True))
async def add_keyframes(map_name: str, request: Request, state: State, _: WriteAccess) -> KeyframeBatchOut:
    """Add several scans in one all-or-nothing transaction (multipart: one ``scan`` part per entry)."""
    record = maps.get_map(state, map_name)
    maps.require_current(state, record)
    meta, scans = await parse_request(request, KeyframeBatchCreate, state.settings, batch_field="keyframes")
    if len(scans) > state.settings.max_batch_scans:
        raise ApiError(413, "batch_too_large",
                       f"{len(scans)} scans, the limit is {state.settings.max_batch_scans}")
    clock = Clock()
    embedded = await embedding.embed(state, maps.spec_of(record), scans, clock)
    added = await keyframes.add_keyframes(state, record, meta.keyframes, embedded)
    return KeyframeBatchOut(items=[keyframes.keyframe_public(record, kf) for kf in added])


@router.get("", operation_id="list_keyframes", response_model=KeyframeList, responses=errors(400, 404))
async def list_keyframes(map_name: str, state: State, _: ReadAccess, cursor: str | None = None,
                         limit: Annotated[int, Query(gt=0)] = 100) -> KeyframeList:
    """Keyframes in insertion order, ``limit`` per page; follow ``next_cursor``."""
    record = maps.get_map(state, map_name)
    limit = min(limit, state.settings.max_page)
    page = state.store.list_keyframes(record.id, decode_id_cursor("kf", cursor), limit + 1)
    more = len(page) > limit
    page = page[:limit]
    return KeyframeList(items=[keyframes.keyframe_public(record, kf) for kf in page],
                        next_cursor=encode_cursor("kf", page[-1].id) if more else None)


@router.get("/{keyframe_id}", operation_id="get_keyframe", response_model=KeyframePublic,
            responses=errors(404))
async def get_keyframe(map_name: str, keyframe_id: RowId, state: State, _: ReadAccess) -> KeyframePublic:
    record = maps.get_map(state, map_name)
    kf = state.store.get_keyframe(record.id, keyframe_id)
    if kf is None:
        raise ApiError(404, "keyframe_not_found", f"map {map_name!r} has no keyframe {keyframe_id}")
    return keyframes.keyframe_public(record, kf)


@router.get("/{keyframe_id}/range-image", operation_id="get_range_image", response_class=Response,
            responses={**errors(404), 200: {"content": {PNG_MEDIA_TYPE: {
                "schema": {"type": "string", "format": "binary"}}}}})
async def get_range_image(map_name: str, keyframe_id: RowId, state: State, _: ReadAccess) -> Response:
    """The keyframe's stored range image as an 8-bit greyscale PNG (one pixel per range-image pixel; near is
    bright, no return is black). 404 ``range_image_not_stored`` when the map keeps no range images."""
    record = maps.get_map(state, map_name)
    if state.store.get_keyframe(record.id, keyframe_id) is None:
        raise ApiError(404, "keyframe_not_found", f"map {map_name!r} has no keyframe {keyframe_id}")
    blob = (await run_in_threadpool(state.store.get_range_images, [keyframe_id])).get(keyframe_id)
    if blob is None:
        raise ApiError(404, "range_image_not_stored", f"map {map_name!r} keeps no range images")
    max_range = float(record.geometry["max_range"])
    png = await run_in_threadpool(lambda: range_image_png(codec.decode_range_image(blob), max_range))
    return Response(png, media_type=PNG_MEDIA_TYPE)


@router.delete("/{keyframe_id}", operation_id="delete_keyframe", status_code=204, responses=errors(404))
async def delete_keyframe(map_name: str, keyframe_id: RowId, state: State, _: WriteAccess) -> Response:
    record = maps.get_map(state, map_name)
    if not await run_in_threadpool(state.store.delete_keyframe, record.id, keyframe_id):
        raise ApiError(404, "keyframe_not_found", f"map {map_name!r} has no keyframe {keyframe_id}")
    if maps.get_index(state, record).remove([keyframe_id]):  # not if the change feed came first
        state.metrics.keyframes.labels(record.name).dec()
    return Response(status_code=204)
