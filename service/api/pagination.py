"""Opaque cursors: base64url of the last item's sort key, so clients cannot depend on their layout."""

from __future__ import annotations

import base64
import binascii

from service.api.deps import MAX_ROW_ID
from service.errors import ApiError


def encode_cursor(kind: str, key: str | int) -> str:
    return base64.urlsafe_b64encode(f"{kind}:{key}".encode()).decode().rstrip("=")


def decode_cursor(kind: str, cursor: str | None) -> str | None:
    if not cursor:
        return None
    try:
        text = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
    except (binascii.Error, UnicodeDecodeError, ValueError) as exc:
        raise ApiError(400, "bad_cursor", "the cursor is not one this API handed out") from exc
    prefix, _, key = text.partition(":")
    if prefix != kind or not key:
        raise ApiError(400, "bad_cursor", "the cursor is not one this API handed out")
    return key


def decode_id_cursor(kind: str, cursor: str | None) -> int:
    """The row id a ``kind`` cursor of row ids holds, 0 for the first page; 400 ``bad_cursor`` otherwise."""
    after = decode_cursor(kind, cursor)
    if after is None:
        return 0
    if not (after.isascii() and after.isdigit() and int(after) <= MAX_ROW_ID):
        raise ApiError(400, "bad_cursor", "the cursor is not one this API handed out")
    return int(after)
