"""The map viewer: the static page in service/ui/ (plain HTML, JS and CSS, no build step), served at /ui.

The page itself needs no key (service/middleware.py leaves routes that are not API routes open); it asks
for one once and sends it in the API key header with every API call it makes. Its responses carry a
Content-Security-Policy that lets it load only its own files and talk only to this service, so nothing
from elsewhere can run in the page that holds the key.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from starlette.responses import Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

UI_DIR = Path(__file__).resolve().parent / "ui"
UI_PATH = "/ui"
SECURITY_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; style-src 'self'; "
                               "script-src 'self'; connect-src 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


class ViewerFiles(StaticFiles):
    """StaticFiles with the viewer's security headers on every answer."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        response.headers.update(SECURITY_HEADERS)
        return response


def mount_viewer(app: FastAPI) -> None:
    """Serve service/ui/ at /ui/ (``/ui`` redirects there; index.html for the folder)."""
    app.mount(UI_PATH, ViewerFiles(directory=UI_DIR, html=True), name="ui")
