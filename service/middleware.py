"""The request guard: a pure ASGI middleware that decides on a request before any of its body is read.

In order, for every HTTP request:

0. a request line and headers past ``max_header_bytes`` are refused (431);
1. the route's least role (declared by its ``ReadAccess`` / ``WriteAccess`` / ``AdminAccess`` dependency,
   see service/api/deps.py) and body limit are looked up from the method and path;
2. on a keyed route: the ``X-API-Key`` is authenticated and its role checked (401 / 403), and its quota
   taken (429 with ``Retry-After``, service/quotas.py);
3. a ``Content-Length`` past the route's limit is refused (413) and a malformed one too (400);
4. the body is then counted as it streams (chunked bodies included) and refused at the first byte past
   the limit (413), and refused when it has not arrived within ``body_timeout_s`` (408);
5. a client that goes away before its body is complete is logged in one line.

So a request without a valid key is answered without reading a byte of its body, and no body, declared or
streamed, is read past its limit. FastAPI parses JSON bodies before it solves an endpoint's dependencies,
which is why this cannot be a dependency. The dependencies still check the key and role themselves.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from typing import Any

import anyio
from fastapi import FastAPI
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect
from starlette.responses import JSONResponse
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import hash_key, role_allows
from service.quotas import RequestQuotas

log = logging.getLogger("cctnet.service")

# Operations anyone may call; every other API route must declare a role (checked when the table is built).
OPEN_OPERATIONS = frozenset({"health", "ready"})
# Operations whose body limit is max_import_bytes instead of max_body_bytes.
IMPORT_OPERATIONS = frozenset({"import_map"})
ROLE_ATTRIBUTE = "required_role"  # set on the role-checking dependency by service/api/deps.py


class _Refused(Exception):
    """Raised from the guarded ``receive`` when the body breaks a rule; the guard answers instead."""


@dataclass(frozen=True)
class _RouteRule:
    pattern: re.Pattern[str]
    methods: frozenset[str]
    role: str | None  # None: open
    large_body: bool


def _route_contexts(app: FastAPI) -> list[tuple[str, frozenset[str], Any]]:
    """(path, methods, route) of every route, included routers too (FastAPI >= 0.16x nests them)."""
    try:
        from fastapi.routing import iter_route_contexts
    except ImportError:  # pragma: no cover - older FastAPI flattens included routes into app.routes
        return [(r.path, frozenset(r.methods or ()), r) for r in app.routes if hasattr(r, "path")]
    return [(c.path, frozenset(c.methods or ()), c.route) for c in iter_route_contexts(app.routes)
            if c.path is not None]


def _declared_role(route: APIRoute) -> str | None:
    stack = list(route.dependant.dependencies)
    while stack:
        dep = stack.pop()
        role = getattr(dep.call, ROLE_ATTRIBUTE, None)
        if role is not None:
            return str(role)
        stack.extend(dep.dependencies)
    return None


def route_rules(app: FastAPI) -> list[_RouteRule]:
    """The guard's view of the app's routes, in routing order. Raises RuntimeError for an API route that
    is neither open nor keyed, so a route cannot be added without deciding who may call it."""
    rules = []
    for path, methods, route in _route_contexts(app):
        role = None
        large = False
        if isinstance(route, APIRoute):
            role = _declared_role(route)
            large = route.operation_id in IMPORT_OPERATIONS
            if role is None and route.operation_id not in OPEN_OPERATIONS:
                raise RuntimeError(f"route {route.operation_id!r} ({path}) declares no role and is not open")
        rules.append(_RouteRule(compile_path(path)[0], methods, role, large))
    return rules


def _error(status: int, code: str, detail: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"code": code, "detail": detail}, status_code=status, headers=headers)


class RequestGuard:
    """``app.add_middleware(RequestGuard, state=service_state)``; see the module docstring."""

    def __init__(self, app: ASGIApp, state: Any) -> None:  # state: service.app.ServiceState
        self.app = app
        self.state = state
        self.quotas = RequestQuotas(state.settings.quota_per_s, state.settings.quota_burst)
        self._rules: list[_RouteRule] | None = None

    def _rule(self, scope: Scope) -> _RouteRule | None:
        if self._rules is None:
            self._rules = route_rules(scope["app"])
        path, method = scope["path"], scope["method"]
        for rule in self._rules:
            if method in rule.methods and rule.pattern.match(path):
                return rule
        return None  # unmatched: the router answers 404 / 405 without reading the body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rule = self._rule(scope)
        refusal = _header_size_refusal(scope, self.state.settings.max_header_bytes)
        if refusal is None:
            refusal = await self._admit(scope, rule)
        if refusal is None:
            settings = self.state.settings
            limit = settings.max_import_bytes if rule is not None and rule.large_body \
                else settings.max_body_bytes
            refusal = _declared_length_refusal(scope, limit)
            if refusal is None:
                await _GuardedCall(self.app, scope, receive, send, limit, settings.body_timeout_s).run()
                return
        await refusal(scope, receive, send)

    async def _admit(self, scope: Scope, rule: _RouteRule | None) -> JSONResponse | None:
        """The answer refusing the caller (401 / 403 / 429 / 503), or None to go ahead."""
        if rule is None or rule.role is None:
            return None
        state = self.state
        if not state.ready:
            return _error(503, "not_ready", "the service is starting or stopping")
        settings = state.settings
        if not settings.auth_enabled:
            return None
        header = settings.api_key_header
        key = _header(scope, header.lower().encode("latin-1"))
        if not key:
            return _error(401, "missing_api_key", f"send an API key in the {header} header")
        record = await run_in_threadpool(state.store.find_api_key, hash_key(key))
        if record is None:
            return _error(401, "invalid_api_key", "the API key is not known")
        if not role_allows(record.role, rule.role):
            return _error(403, "forbidden", f"this needs the {rule.role} role; the key has {record.role}")
        wait_s = self.quotas.take(record.key_hash)
        if wait_s:
            return _error(429, "quota_exceeded",
                          f"this key's quota is {settings.quota_per_s:g} requests/s (burst "
                          f"{settings.quota_burst}); retry in {wait_s} s", {"Retry-After": str(wait_s)})
        return None


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", ()):
        if key == name:
            return value.decode("latin-1")
    return None


def _header_size_refusal(scope: Scope, limit: int) -> JSONResponse | None:
    """431 when the request line and headers, as sent on the wire, exceed ``limit`` bytes."""
    target = len(scope.get("raw_path") or b"") + len(scope.get("query_string") or b"")
    line = len(scope["method"]) + target + 13  # "GET /path?query HTTP/1.1\r\n"
    size = line + sum(len(key) + len(value) + 4 for key, value in scope.get("headers", ())) + 2
    if size <= limit:
        return None
    return _error(431, "headers_too_large",
                  f"the request line and headers have {size} bytes, the limit is {limit}")


def _declared_length_refusal(scope: Scope, limit: int) -> JSONResponse | None:
    declared = _header(scope, b"content-length")
    if declared is None:
        return None
    if not declared.strip().isdigit():
        return _error(400, "bad_content_length", f"Content-Length {declared[:40]!r} is not a number")
    size = int(declared)
    if size > limit:
        return _error(413, "body_too_large", f"the body has {size} bytes, the limit is {limit}")
    return None


class _GuardedCall:
    """One request through the app with its body counted and timed; the guard answers a refusal itself
    (the app's own answer to the cut-off body, if it made one, is dropped)."""

    def __init__(self, app: ASGIApp, scope: Scope, receive: Receive, send: Send, limit: int,
                 timeout_s: float) -> None:
        self.app, self.scope, self._receive, self._send = app, scope, receive, send
        self.limit = limit
        self.timeout_s = timeout_s
        self.deadline = anyio.current_time() + timeout_s
        self.received = 0
        # HTTP/1.1: without either header the body is empty (h11 delivers one empty message)
        self.body_done = _header(scope, b"content-length") is None and \
            _header(scope, b"transfer-encoding") is None
        self.refusal: JSONResponse | None = None
        self.started = False
        self.gone = False

    async def run(self) -> None:
        try:
            await self.app(self.scope, self.receive, self.send)
        except ClientDisconnect:
            if not self.gone:
                raise
        except Exception:
            if self.refusal is None:
                raise
        if self.refusal is not None and not self.started:
            await self.refusal(self.scope, self._empty_receive, self._send)
        elif self.gone and not self.started:  # nobody listens; a response keeps the server's books straight
            await _error(400, "client_disconnected", "the client went away")(
                self.scope, self._empty_receive, self._send)

    async def receive(self) -> Message:
        if self.refusal is not None:
            raise _Refused
        if self.body_done:
            return await self._receive()
        remaining = self.deadline - anyio.current_time()
        message: Message | None = None
        if remaining > 0:
            with anyio.move_on_after(remaining):
                message = await self._receive()
        if message is None:
            self.refusal = _error(408, "request_timeout",
                                  f"the request body did not arrive within {self.timeout_s:g} s")
            raise _Refused
        if message["type"] == "http.disconnect":
            self.gone = True
            log.warning("client went away after %d body bytes: %s %s", self.received, self.scope["method"],
                        self.scope["path"])
            self.body_done = True
            return message
        self.received += len(message.get("body", b""))
        if self.received > self.limit:
            self.refusal = _error(413, "body_too_large", f"the body exceeds the limit of {self.limit} bytes")
            raise _Refused
        if not message.get("more_body", False):
            self.body_done = True
        return message

    async def send(self, message: Message) -> None:
        if self.refusal is not None:
            return
        if message["type"] == "http.response.start":
            self.started = True
        await self._send(message)

    @staticmethod
    async def _empty_receive() -> Message:
        return {"type": "http.disconnect"}
