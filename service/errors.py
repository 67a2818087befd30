"""One error shape for the whole API: ``{"code": stable_machine_name, "detail": human text}``."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from model.formats import FormatError

# FormatError codes that are about size, not shape: 413 instead of 400.
_TOO_LARGE_CODES = frozenset({"too_many_points"})


class ApiError(Exception):
    """Raised anywhere in a request; rendered as JSON with ``status``."""

    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.code = code
        self.detail = detail


def not_found(code: str, detail: str) -> ApiError:
    return ApiError(404, code, detail)


def _json(status: int, code: str, detail: str) -> JSONResponse:
    return JSONResponse(status_code=status, content={"code": code, "detail": detail})


def validation_detail(exc: RequestValidationError | ValidationError) -> str:
    parts = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p != "body")
        parts.append(f"{loc or 'body'}: {err.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return _json(exc.status, exc.code, exc.detail)

    @app.exception_handler(FormatError)
    async def _format_error(_: Request, exc: FormatError) -> JSONResponse:
        return _json(413 if exc.code in _TOO_LARGE_CODES else 400, exc.code, exc.detail)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return _json(422, "validation_error", validation_detail(exc))

    @app.exception_handler(ValidationError)
    async def _pydantic(_: Request, exc: ValidationError) -> JSONResponse:
        return _json(422, "validation_error", validation_detail(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        # 400 comes from FastAPI when a JSON body is not even text (invalid UTF-8): "bad_body".
        codes = {400: "bad_body", 404: "not_found", 405: "method_not_allowed"}
        return _json(exc.status_code, codes.get(exc.status_code, "http_error"), str(exc.detail))
