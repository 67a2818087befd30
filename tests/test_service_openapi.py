"""The committed OpenAPI contract matches the app (regenerate with `make openapi`)."""

import json
from pathlib import Path

from service.app import create_app
from service.config import Settings
from service.openapi import openapi_json

COMMITTED = Path(__file__).resolve().parent.parent / "openapi" / "openapi.json"
OPERATION_IDS = {
    "health", "ready", "metrics", "get_model", "create_api_key", "list_api_keys", "delete_api_key",
    "create_map", "list_maps", "get_map", "delete_map", "reembed_map", "add_keyframe", "add_keyframes",
    "list_keyframes", "get_keyframe", "delete_keyframe", "query_map", "localize", "describe_scan",
    "snapshot_map", "import_map", "list_closures", "get_range_image",
}


def _current() -> str:
    return openapi_json(create_app(Settings(auth_enabled=True)))


def test_committed_openapi_has_not_drifted():
    assert COMMITTED.read_text() == _current(), "openapi/openapi.json is stale: run `make openapi`"


def test_operation_ids_are_stable_and_scan_bodies_documented():
    doc = json.loads(_current())
    ops = {op["operationId"]: op for path in doc["paths"].values() for op in path.values()}
    assert set(ops) == OPERATION_IDS
    body = ops["query_map"]["requestBody"]["content"]
    assert {"multipart/form-data", "application/json", "application/octet-stream"} <= set(body)
    assert body["application/json"]["schema"]["$ref"].endswith("/QueryIn")
    for name in ("QueryIn", "KeyframeCreate", "LocalizeIn", "QueryFilters", "PoseIn", "ErrorOut"):
        assert name in doc["components"]["schemas"]
    assert doc["components"]["schemas"]["MapCreate"]["examples"]
    assert "Eq. 11" in doc["components"]["schemas"]["Hit"]["properties"]["similarity"]["description"]
    assert ops["query_map"]["responses"]["404"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "/ErrorOut")


def test_limits_and_closed_request_models_are_in_the_schema():
    schemas = json.loads(openapi_json(create_app(Settings(auth_enabled=True, max_tags=7, max_id_length=9,
                                                          max_metadata_bytes=99))))["components"]["schemas"]
    for name in ("KeyframeCreate", "LocalizeIn"):
        props = schemas[name]["properties"]
        assert props["tags"]["maxItems"] == 7 and props["tags"]["items"]["maxLength"] == 9
        assert props["robot_id"]["maxLength"] == props["session_id"]["maxLength"] == 9
        assert props["metadata"]["x-max-bytes"] == 99
    for name in ("KeyframeCreate", "QueryIn", "QueryFilters", "MapCreate", "PoseIn", "ApiKeyCreate",
                 "LidarGeometry"):
        assert schemas[name]["additionalProperties"] is False, name
    doc = json.loads(_current())
    for path in doc["paths"].values():
        for op in path.values():
            if op["operationId"] not in ("health", "ready"):
                assert {"401", "403", "408", "413", "429"} <= set(op["responses"]), op["operationId"]
