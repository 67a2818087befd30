"""The OpenAPI document, with the hand-parsed scan request models added to ``components.schemas``.

``cctnet openapi`` writes it to openapi/openapi.json; tests/test_service_openapi.py fails on drift.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from service.config import Settings
from service.schemas import DescriptorIn, KeyframeBatchCreate, KeyframeCreate, LocalizeIn, QueryIn

BODY_MODELS = (KeyframeCreate, KeyframeBatchCreate, QueryIn, LocalizeIn, DescriptorIn)
ROW_MODELS = ("KeyframeCreate", "LocalizeIn")  # schemas whose rows service/validation.py bounds


def build_openapi(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    _, defs = models_json_schema([(m, "validation") for m in BODY_MODELS],
                                 ref_template="#/components/schemas/{model}")
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for name, schema in defs.get("$defs", {}).items():
        schemas.setdefault(name, schema)
    _row_limits(schemas, app.state.service.settings)
    doc["components"]["schemas"] = dict(sorted(schemas.items()))
    app.openapi_schema = doc
    return doc


def _row_limits(schemas: dict[str, Any], settings: Settings) -> None:
    """The server's configured row limits (enforced by service/validation.py with the settings as
    validation context, so they are not in the models' static schemas) written into the document."""
    for name in ROW_MODELS:
        props = schemas[name]["properties"]
        for field in ("robot_id", "session_id"):
            props[field]["maxLength"] = settings.max_id_length
        props["tags"]["maxItems"] = settings.max_tags
        props["tags"]["items"]["maxLength"] = settings.max_id_length
        props["metadata"]["x-max-bytes"] = settings.max_metadata_bytes
    session = schemas["QueryIn"]["properties"]["session_id"]
    for option in session.get("anyOf", [session]):
        if option.get("type") == "string":
            option["maxLength"] = settings.max_id_length


def openapi_json(app: FastAPI) -> str:
    """Deterministic text (sorted keys, trailing newline) so the committed file diffs cleanly."""
    return json.dumps(build_openapi(app), indent=2, sort_keys=True) + "\n"
