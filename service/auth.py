"""API keys with roles. Keys are random 32-byte tokens; only their SHA-256 is stored.

A plain (unsalted) SHA-256 is enough because the keys are high-entropy random strings, not passwords:
there is nothing to brute-force from a dictionary. Roles are ordered: admin > write > read.
"""

from __future__ import annotations

import hashlib
import secrets

KEY_PREFIX = "cct_"
KEY_BYTES = 32
ROLE_RANK = {"read": 1, "write": 2, "admin": 3}


def generate_key() -> str:
    return KEY_PREFIX + secrets.token_urlsafe(KEY_BYTES)


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def role_allows(have: str, need: str) -> bool:
    return ROLE_RANK.get(have, 0) >= ROLE_RANK[need]
