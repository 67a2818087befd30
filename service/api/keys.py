"""API key management (admin role). The secret is returned once, at creation; only its hash is kept."""

from __future__ import annotations

from fastapi import APIRouter, Response

from service.api.deps import AdminAccess, RowId, State, errors
from service.auth import generate_key, hash_key
from service.errors import ApiError
from service.schemas import ApiKeyCreate, ApiKeyCreated, ApiKeyList, ApiKeyPublic
from service.store.base import LastAdminKey

router = APIRouter(prefix="/v1/keys", tags=["keys"])


@router.post("", operation_id="create_api_key", status_code=201, response_model=ApiKeyCreated,
             responses=errors(400, 422))
async def create_key(body: ApiKeyCreate, state: State, _: AdminAccess) -> ApiKeyCreated:
    key = generate_key()
    rec = state.store.add_api_key(body.name, body.role, hash_key(key))
    return ApiKeyCreated(id=rec.id, name=rec.name, role=rec.role, created_at=rec.created_at, key=key)


@router.get("", operation_id="list_api_keys", response_model=ApiKeyList, responses=errors())
async def list_keys(state: State, _: AdminAccess) -> ApiKeyList:
    return ApiKeyList(items=[ApiKeyPublic(id=k.id, name=k.name, role=k.role, created_at=k.created_at)
                             for k in state.store.list_api_keys()])


@router.delete("/{key_id}", operation_id="delete_api_key", status_code=204, responses=errors(404, 409))
async def delete_key(key_id: RowId, state: State, _: AdminAccess) -> Response:
    """Revoke a key at once. 409 ``last_admin_key`` for the only admin key (mint another first)."""
    try:
        deleted = state.store.delete_api_key(key_id)
    except LastAdminKey as exc:
        raise ApiError(409, "last_admin_key", f"{exc}; create another admin key before deleting it") from exc
    if not deleted:
        raise ApiError(404, "api_key_not_found", f"no API key with id {key_id}")
    return Response(status_code=204)
