"""Snapshot a map to an archive, and import one."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from model.range_image import LidarSpec
from service import indexing, maps
from service.api.deps import AdminAccess, ReadAccess, State, errors
from service.decode import read_body
from service.errors import ApiError
from service.schemas import MAP_NAME_PATTERN, MapPublic
from service.snapshot import build_snapshot, check_blob_shapes, parse_snapshot, read_members
from service.store.base import MapExists

router = APIRouter(tags=["snapshots"])
ARCHIVE_MEDIA_TYPE = "application/gzip"


@router.get("/v1/maps/{map_name}/snapshot", operation_id="snapshot_map", response_class=Response,
            responses={**errors(404), 200: {"content": {ARCHIVE_MEDIA_TYPE: {
                "schema": {"type": "string", "format": "binary"}}}}})
async def snapshot_map(map_name: str, state: State, _: ReadAccess) -> Response:
    """The map's rows (descriptors, features, range images, poses, metadata) as a .tar.gz."""
    record = maps.get_map(state, map_name)
    rows = await run_in_threadpool(state.store.snapshot_rows, record.id)
    data = await run_in_threadpool(build_snapshot, rows)
    return Response(data, media_type=ARCHIVE_MEDIA_TYPE,
                    headers={"Content-Disposition": f'attachment; filename="{record.name}.tar.gz"'})


@router.post("/v1/maps/import", operation_id="import_map", status_code=201, response_model=MapPublic,
             responses=errors(400, 404, 409, 413, 422),
             openapi_extra={"requestBody": {"required": True, "content": {ARCHIVE_MEDIA_TYPE: {
                 "schema": {"type": "string", "format": "binary"}}}}})
async def import_map(request: Request, state: State, _: AdminAccess,
                     name: Annotated[str | None, Query(pattern=MAP_NAME_PATTERN)] = None) -> MapPublic:
    """Create a map from a snapshot (admin), under its own name or ``?name=``. Nothing is written unless
    the whole archive is valid. A snapshot of another model is imported with ``needs_reembed``. 404
    ``map_not_found`` when an admin deleted the new map before the import finished."""
    archive = await read_body(request, state.settings.max_import_bytes)
    members = read_members(archive, state.settings.max_snapshot_bytes, state.settings.max_snapshot_ratio)
    imported = parse_snapshot(members, None)
    m_checksum = str(imported.map["model_checksum"])
    if m_checksum == state.model.checksum:
        imported = parse_snapshot(members, int(state.model.config.descriptor_dim))
    target = name or str(imported.map["name"])
    if not re.fullmatch(MAP_NAME_PATTERN, target):
        raise ApiError(422, "bad_map_name", f"map name {target!r} is not valid; pass ?name=")
    try:
        spec = LidarSpec.from_dict(dict(imported.map["geometry"]))
    except (TypeError, ValueError) as exc:
        raise ApiError(400, "bad_snapshot", f"invalid geometry: {exc}") from exc
    maps.check_geometry(state, spec)
    same_model = m_checksum == state.model.checksum
    stored = maps.image_spec(state, spec)
    feature_shape = (int(state.model.config.d_model), stored.width) if same_model else None
    check_blob_shapes(imported, stored.shape, feature_shape)
    kind = str(imported.map["index_kind"])
    if kind not in ("flat", "hnsw"):
        raise ApiError(400, "bad_snapshot", f"unknown index kind {kind!r}")
    try:
        record = await run_in_threadpool(state.store.create_map, target, spec.to_dict(), kind,
                                         str(imported.map["description"]),
                                         bool(imported.map["keep_range_images"]), m_checksum,
                                         bool(imported.map.get("store_column_features", True)),
                                         imported.keyframes)
    except MapExists as exc:
        raise ApiError(409, "map_exists", f"a map named {target!r} exists; pass ?name=") from exc
    # off the event loop: indexing an imported map computes its keyframes' ring keys from their images
    await run_in_threadpool(indexing.index_new_map, state, record)
    return maps.map_public(state, record)
