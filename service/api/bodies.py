"""OpenAPI descriptions of the scan-carrying request bodies, parsed by hand in service/decode.py.

Their JSON models are added to ``components.schemas`` by service/openapi.py.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel

SCAN_MEDIA_TYPES = ("application/octet-stream", "application/x-npy", "application/x-pcd", "application/x-ply",
                    "application/x-ros2-pointcloud2")


def _ref(model: type[BaseModel]) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{model.__name__}"}


def scan_body(model: type[BaseModel], batch: bool = False) -> dict[str, Any]:
    """``openapi_extra`` for an endpoint taking ``model`` plus one scan (or, with ``batch``, several)."""
    scan_part: dict[str, Any] = {"type": "string", "format": "binary"}
    if batch:
        scan_part = {"type": "array", "items": scan_part}
    content: dict[str, Any] = {
        "multipart/form-data": {"schema": {
            "type": "object", "required": ["scan"],
            "properties": {"scan": scan_part, "meta": {
                "type": "string", "description": f"JSON text of {model.__name__}"}}}},
        "application/json": {"schema": _ref(model)},
    }
    if not batch:
        for media in SCAN_MEDIA_TYPES:
            content[media] = {"schema": {"type": "string", "format": "binary"}}
    return {"requestBody": {"required": True, "content": content}}


def meta_param(model: type[BaseModel]) -> dict[str, Any]:
    return {"name": "meta", "in": "query", "required": False,
            "description": f"raw-body requests only: URL-encoded JSON of {model.__name__}",
            "schema": {"type": "string"}}


def format_param() -> dict[str, Any]:
    return {"name": "format", "in": "query", "required": False,
            "description": "raw-body requests only: kitti_bin, npy, pcd, ply or ros2_pointcloud2 "
                           "(detected when omitted, except ros2_pointcloud2)",
            "schema": {"type": "string"}}


def scan_endpoint(model: type[BaseModel], batch: bool = False) -> dict[str, Any]:
    extra = scan_body(model, batch)
    if not batch:
        extra["parameters"] = [meta_param(model), format_param()]
    return extra
