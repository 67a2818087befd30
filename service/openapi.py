"""The OpenAPI document, with the hand-parsed scan request models added to ``components.schemas``.

``cctnet openapi`` writes it to openapi/openapi.json; tests/test_service_openapi.py fails on drift.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from service.schemas import DescriptorIn, KeyframeBatchCreate, KeyframeCreate, LocalizeIn, QueryIn

BODY_MODELS = (KeyframeCreate, KeyframeBatchCreate, QueryIn, LocalizeIn, DescriptorIn)


def build_openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    _, defs = models_json_schema([(m, "validation") for m in BODY_MODELS],
                                 ref_template="#/components/schemas/{model}")
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for name, schema in defs.get("$defs", {}).items():
        schemas.setdefault(name, schema)
    doc["components"]["schemas"] = dict(sorted(schemas.items()))
    app.openapi_schema = doc
    return doc


def openapi_json(app: FastAPI) -> str:
    """Deterministic text (sorted keys, trailing newline) so the committed file diffs cleanly."""
    return json.dumps(build_openapi(app), indent=2, sort_keys=True) + "\n"
