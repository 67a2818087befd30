"""Serving the app with uvicorn, with a deadline on request headers.

uvicorn closes idle keep-alive connections, but it gives a client that never finishes its request line
and headers all the time it wants, and one that drips a byte every few seconds keeps the keep-alive timer
from ever firing: a handful of such clients hold connections open for ever (slowloris). The protocol here
closes a connection that has not completed a request's headers within ``header_timeout_s`` of connecting
or of its previous answer. Bodies have their own deadline (service/middleware.py, ``body_timeout_s``).

h11 refuses headers still incomplete past ``max_header_bytes``; the protocol answers that, and any request
h11 cannot parse, in the API's JSON error shape (431 or 400) instead of uvicorn's plain-text 400.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from service.config import Settings

log = logging.getLogger("cctnet.service")


def header_deadline_protocol(header_timeout_s: float, max_header_bytes: int) -> type[asyncio.Protocol]:
    """uvicorn's h11 protocol with the header deadline and JSON protocol errors (a class, as uvicorn's
    ``http`` option takes)."""
    import json

    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeaderDeadlineProtocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            self._arm()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # the next request on this connection gets the same deadline

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        def send_400_response(self, msg: str) -> None:
            """h11 could not parse the request: answer in the API's error shape, 431 when the headers were
            still incomplete past ``max_header_bytes`` (h11's limit, see ``serve``), else 400."""
            if len(self.conn.trailing_data[0]) > max_header_bytes:
                detail = f"the request line and headers exceed {max_header_bytes} bytes"
                status, body = 431, {"code": "headers_too_large", "detail": detail}
            else:
                status, body = 400, {"code": "bad_http_request", "detail": msg}
            headers = [(b"content-type", b"application/json"), (b"connection", b"close")]
            for event in (h11.Response(status_code=status, headers=headers),
                          h11.Data(data=json.dumps(body).encode()), h11.EndOfMessage()):
                self.transport.write(self.conn.send(event))
            self.transport.close()

        def _arm(self) -> None:
            self._disarm()
            self._header_timer = self.loop.call_later(header_timeout_s, self._expired)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _expired(self) -> None:
            self._header_timer = None
            # IDLE: the client has not completed a request's line and headers (h11 moves past IDLE then)
            if self.conn.their_state is not h11.IDLE or self.transport.is_closing():
                return
            if self.conn.trailing_data[0]:  # part of a request came, then too little: a slow client
                client = f"{self.client[0]}:{self.client[1]}" if self.client else "a client"
                log.warning("closing the connection of %s: no complete request headers within %g s", client,
                            header_timeout_s)
            self.transport.close()  # otherwise an idle keep-alive connection

    return HeaderDeadlineProtocol


def serve(app: Any, settings: Settings, log_level: str = "info") -> None:
    """Run ``app`` (blocking) on ``settings.host``/``port`` with the header deadline."""
    import uvicorn

    uvicorn.run(app, host=settings.host, port=settings.port, log_level=log_level,
                http=header_deadline_protocol(settings.header_timeout_s, settings.max_header_bytes),
                h11_max_incomplete_event_size=settings.max_header_bytes)
