"""Dependencies shared by the routers: the service state (``request.app.state.service``) and role checks.

Routers reach the service only through these ``Annotated`` aliases, never by importing the app.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Path, Request
from fastapi.security import APIKeyHeader

from service.auth import hash_key, role_allows
from service.errors import ApiError
from service.schemas import ErrorOut
from service.state import ServiceState

API_KEY_HEADER = "X-API-Key"
# SQLite rowids are signed 64-bit: a larger id in a path would overflow the driver (500) instead of a 404.
MAX_ROW_ID = 2**63 - 1
RowId = Annotated[int, Path(ge=0, le=MAX_ROW_ID, description="a row id (64-bit)")]
_api_key = APIKeyHeader(name=API_KEY_HEADER, auto_error=False,
                        description="an API key; roles: read < write < admin")


@dataclass(frozen=True)
class Principal:
    name: str
    role: str


def get_any_state(request: Request) -> ServiceState:
    """The service state, ready or not (for the readiness probe)."""
    state: ServiceState = request.app.state.service
    return state


def get_state(state: Annotated[ServiceState, Depends(get_any_state)]) -> ServiceState:
    """The service state, or 503 ``not_ready`` while the service is starting or stopping."""
    if not state.ready:
        raise ApiError(503, "not_ready", "the service is starting or stopping")
    return state


AnyState = Annotated[ServiceState, Depends(get_any_state)]
State = Annotated[ServiceState, Depends(get_state)]


def _require(role: str):  # noqa: ANN202 - returns a FastAPI dependency
    def check(state: State, key: Annotated[str | None, Depends(_api_key)]) -> Principal:
        if not state.settings.auth_enabled:
            return Principal("anonymous", "admin")
        if not key:
            raise ApiError(401, "missing_api_key", f"send an API key in the {API_KEY_HEADER} header")
        record = state.store.find_api_key(hash_key(key))
        if record is None:
            raise ApiError(401, "invalid_api_key", "the API key is not known")
        if not role_allows(record.role, role):
            raise ApiError(403, "forbidden", f"this needs the {role} role; the key has {record.role}")
        return Principal(record.name, record.role)

    check.required_role = role  # type: ignore[attr-defined]  # read by service/middleware.py
    return check


ReadAccess = Annotated[Principal, Depends(_require("read"))]
WriteAccess = Annotated[Principal, Depends(_require("write"))]
AdminAccess = Annotated[Principal, Depends(_require("admin"))]


def errors(*statuses: int) -> dict[int | str, dict[str, object]]:
    """OpenAPI ``responses``: each listed status, and those service/middleware.py may give any keyed route
    (401, 403, 408, 413, 429) and 422, answers with ErrorOut."""
    return {s: {"model": ErrorOut} for s in sorted({401, 403, 408, 413, 422, 429, *statuses})}
