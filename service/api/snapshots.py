"""Snapshot a map to an archive, and import one."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from service import closures, indexing, maps
from service.api.deps import AdminAccess, ReadAccess, State, errors
from service.decode import read_body
from service.errors import ApiError
from service.schemas import MAP_NAME_PATTERN, MapPublic
from service.snapshot import ImportTarget, build_snapshot, prepare_import
from service.store.base import MapExists

router = APIRouter(tags=["snapshots"])
ARCHIVE_MEDIA_TYPE = "application/gzip"


@router.get("/v1/maps/{map_name}/snapshot", operation_id="snapshot_map", response_class=Response,
            responses={**errors(404), 200: {"content": {ARCHIVE_MEDIA_TYPE: {
                "schema": {"type": "string", "format": "binary"}}}}})
async def snapshot_map(map_name: str, state: State, _: ReadAccess) -> Response:
    """The map's rows (descriptors, features, range images, poses, metadata) and its loop closures as a
    .tar.gz."""
    record = maps.get_map(state, map_name)
    rows = await run_in_threadpool(state.store.snapshot_rows, record.id)
    # read after the keyframes: a closure recorded in between names a keyframe the archive lacks and is left
    # out (build_snapshot), one whose keyframe was deleted in between went with it
    found = await run_in_threadpool(closures.all_closures, state.store, record.id, state.settings.max_page)
    data = await run_in_threadpool(build_snapshot, rows, found)
    return Response(data, media_type=ARCHIVE_MEDIA_TYPE,
                    headers={"Content-Disposition": f'attachment; filename="{record.name}.tar.gz"'})


@router.post("/v1/maps/import", operation_id="import_map", status_code=201, response_model=MapPublic,
             responses=errors(400, 404, 409, 413, 422),
             openapi_extra={"requestBody": {"required": True, "content": {ARCHIVE_MEDIA_TYPE: {
                 "schema": {"type": "string", "format": "binary"}}}}})
async def import_map(request: Request, state: State, _: AdminAccess,
                     name: Annotated[str | None, Query(pattern=MAP_NAME_PATTERN)] = None) -> MapPublic:
    """Create a map from a snapshot (admin), under its own name or ``?name=``, with its loop closures (new
    ids, naming the new keyframes). Nothing is written unless the whole archive is valid; the map, its
    keyframes and closures are one transaction. A snapshot of another model is imported with
    ``needs_reembed``. 404 ``map_not_found`` when an admin deleted the new map before the import finished."""
    archive = await read_body(request, state.settings.max_import_bytes)
    target = ImportTarget(state.settings, state.model.checksum, int(state.model.config.output_dim),
                          int(state.model.config.d_model), lambda spec: maps.check_geometry(state, spec),
                          lambda spec: maps.image_spec(state, spec))
    plan = await run_in_threadpool(prepare_import, archive, name, target)  # CPU-bound: off the event loop
    try:
        record = await run_in_threadpool(state.store.create_map, plan.name, plan.spec.to_dict(),
                                         plan.index_kind, plan.description, plan.keep_range_images,
                                         plan.model_checksum, plan.store_column_features, plan.keyframes,
                                         plan.closures)
    except MapExists as exc:
        raise ApiError(409, "map_exists", f"a map named {plan.name!r} exists; pass ?name=") from exc
    # off the event loop: indexing an imported map computes its keyframes' ring keys from their images
    await run_in_threadpool(indexing.index_new_map, state, record)
    return maps.map_public(state, record)
