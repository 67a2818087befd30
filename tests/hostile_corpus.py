"""A corpus of hostile requests: each must get a 4xx (with the listed code when one is given), never a 5xx.

``build_corpus()`` returns :class:`Hostile` cases for a server whose limits are :data:`LIMITS` (pass them as
``CCTNET_*`` environment variables) and which holds the map :data:`MAP` with the tiny test geometry.
Each case is a plain httpx request description, so a failure prints what to resend.
"""

from __future__ import annotations

import base64
import gzip
import io
import json
import tarfile
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from model.pointcloud2 import PointField, make_cloud
from model.ros2_cdr import serialize_pointcloud2
from service import codec
from tests.service_util import pose_at, synthetic_scan

MAP = "town"
LIMITS = {
    "max_body_bytes": 1 << 20,
    "max_points": 20_000,
    "max_json_points": 200,
    "max_import_bytes": 1 << 20,
    "max_snapshot_bytes": 4 << 20,
    "max_snapshot_ratio": 50.0,
    "header_timeout_s": 2.0,  # tests/test_hostile_input.py's slow clients
    "body_timeout_s": 4.0,
    "quota_per_s": 0,  # the corpus is sent as fast as the server answers; quotas are tested in-process
}
ADMIN_KEY_ID = 3  # tests.reliability_util.seed_keys adds read, write, admin in that order
NO_KEY = {"X-API-Key": ""}  # replaces the client's key: an empty key is a missing one
HEADER_BLOAT = 70 * 1024  # past model.formats.MAX_HEADER_BYTES (64 KiB)
ABSURD_COUNT = 10**12
BOMB_BYTES = 3 << 20  # zeros: under max_snapshot_bytes, far over the ratio
FOUR_XX = frozenset(range(400, 500))
DEEP_JSON = 1500  # nesting past the JSON decoder's recursion limit (1000), under the corpus's ratio limit


@dataclass(frozen=True)
class Hostile:
    name: str
    method: str
    path: str
    request: dict[str, Any] = field(default_factory=dict)  # httpx.Client.request keyword arguments
    status: frozenset[int] = FOUR_XX
    code: str | None = None


def _meta(**extra: Any) -> str:
    return json.dumps({"pose": pose_at(0.0, 0.0), **extra})


def _kf_raw(body: bytes, content_type: str = "application/octet-stream", **params: str) -> dict[str, Any]:
    return {"content": body, "headers": {"Content-Type": content_type}, "params": {"meta": _meta(), **params}}


def _query_raw(body: bytes, content_type: str = "application/octet-stream") -> dict[str, Any]:
    return {"content": body, "headers": {"Content-Type": content_type}, "params": {"meta": "{}"}}


def _kf_file(body: bytes, filename: str = "scan.bin") -> dict[str, Any]:
    return {"files": {"scan": (filename, body)}, "data": {"meta": _meta()}}


def _kitti(points: np.ndarray) -> bytes:
    return np.ascontiguousarray(points, dtype="<f4").tobytes()


def _npy_header(descr: str, shape: tuple[int, ...]) -> bytes:
    """A version-1 .npy header claiming ``shape``, with no data behind it (an absurd claimed count)."""
    text = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}"
    text += " " * (127 - 10 - len(text)) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin1")


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _pcd(header_lines: list[str], body: bytes = b"") -> bytes:
    return ("\n".join(header_lines) + "\n").encode() + body


PCD_OK_HEAD = [
    "VERSION 0.7",
    "FIELDS x y z intensity",
    "SIZE 4 4 4 4",
    "TYPE F F F F",
    "COUNT 1 1 1 1",
    "WIDTH 2",
    "HEIGHT 1",
    "POINTS 2",
]


def _ply(header_lines: list[str], body: bytes = b"") -> bytes:
    return ("\n".join(["ply", *header_lines, "end_header"]) + "\n").encode() + body


PLY_PROPS = ["property float x", "property float y", "property float z"]


def _tar_gz(members: list[tuple[tarfile.TarInfo, bytes]]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for info, data in members:
            tar.addfile(info, io.BytesIO(data) if info.isfile() else None)
    return buf.getvalue()


def _member(name: str, data: bytes = b"{}", kind: bytes = tarfile.REGTYPE, link: str = "") -> tuple:
    info = tarfile.TarInfo(name)
    info.type = kind
    info.linkname = link
    info.size = len(data) if kind == tarfile.REGTYPE else 0
    return info, data


def _manifest(**map_fields: Any) -> bytes:
    m = {
        "name": "imported",
        "geometry": {
            "name": "tiny-16",
            "beams": 16,
            "width": 64,
            "fov_up_deg": 10.0,
            "fov_down_deg": 20.0,
            "max_range": 60.0,
            "min_range": 0.5,
        },
        "index_kind": "flat",
        "description": "",
        "keep_range_images": False,
        "model_checksum": "0" * 64,
    }
    m.update(map_fields)
    return json.dumps({"format": "cctnet-map-snapshot", "version": 1, "keyframes": 0, "map": m}).encode()


def _import(archive: bytes, **params: str) -> dict[str, Any]:
    return {"content": archive, "headers": {"Content-Type": "application/gzip"}, "params": params}


def _cursor(text: str) -> str:
    return base64.urlsafe_b64encode(text.encode()).decode().rstrip("=")


def _multipart(body: bytes, boundary: str | None = "XyZ") -> dict[str, Any]:
    ctype = "multipart/form-data" + (f"; boundary={boundary}" if boundary else "")
    return {"content": body, "headers": {"Content-Type": ctype}}


def _row(**overrides: Any) -> dict[str, Any]:
    """A snapshot row that :func:`_manifest`'s map (another model, no range images) would import."""
    descriptor = np.ones(32, "<f4") / np.sqrt(np.float32(32))
    row = {"pose": np.eye(4).reshape(-1).tolist(), "timestamp": 1.0, "robot_id": "r", "session_id": "s",
           "tags": [], "metadata": {}, "descriptor": base64.b64encode(descriptor.tobytes()).decode(),
           "column_features": base64.b64encode(codec.encode_features(np.zeros((4, 64)))).decode(),
           "range_image": None, "model_checksum": "0" * 64}
    row.update(overrides)
    return row


def _row_archive(row: dict[str, Any], **map_fields: Any) -> dict[str, Any]:
    manifest = _manifest(**map_fields).replace(b'"keyframes": 0', b'"keyframes": 1')
    rows = (json.dumps(row) + "\n").encode()  # NaN becomes the NaN token, as a hand-made archive may hold
    return _import(_tar_gz([_member("manifest.json", manifest), _member("keyframes.jsonl", rows)]))


def _closure(**overrides: Any) -> dict[str, Any]:
    """A closures.jsonl row between :func:`_closure_archive`'s two keyframe rows that would import."""
    row = {"keyframe_row": 1, "matched_row": 0, "relative_pose": np.eye(4).reshape(-1).tolist(),
           "information": np.eye(6).reshape(-1).tolist(), "yaw_deg": 0.0, "verified_overlap": 0.9,
           "fitness_rmse_m": 0.1, "similarity": 0.8}
    row.update(overrides)
    return row


def _closure_archive(closure: dict[str, Any] | str) -> dict[str, Any]:
    """A version 2 snapshot of two keyframe rows and the one closure row (a dict, or its text)."""
    manifest = json.loads(_manifest())
    manifest.update(version=2, keyframes=2, closures=1)
    rows = (json.dumps(_row()) + "\n") * 2
    line = closure if isinstance(closure, str) else json.dumps(closure)
    return _import(_tar_gz([_member("manifest.json", json.dumps(manifest).encode()),
                            _member("keyframes.jsonl", rows.encode()),
                            _member("closures.jsonl", (line + "\n").encode())]))


def _incompressible(n: int) -> str:
    """``n`` random letters: a long string that gzip cannot shrink past the corpus's ratio limit."""
    return "".join(np.random.default_rng(n).choice(list("abcdefghijklmnopqrstuvwxyz"), n))


def _kf_meta(**meta: Any) -> dict[str, Any]:
    return {"files": {"scan": ("a.bin", _kitti(synthetic_scan(1, n=500)))},
            "data": {"meta": json.dumps({"pose": pose_at(0.0, 0.0), **meta})}}


def _hardening_cases(kf: str, query: str) -> list[Hostile]:
    """Authentication before the body, unknown fields, row limits, import by the API's rules."""
    bad_json = {"content": b"{not json", "headers": {"Content-Type": "application/json"}}
    no_key_json = {**bad_json, "headers": {**bad_json["headers"], **NO_KEY}}
    invalid = frozenset({422})
    far = np.full((16, 64), 10.0, np.float32)
    far[2, 3] = 1e30
    rotation_x2 = (np.eye(4) * 2).reshape(-1).tolist()
    rotation_x2[-1] = 1.0
    return [
        Hostile("malformed JSON without a key on create_map", "POST", "/v1/maps",
                no_key_json, frozenset({401}), "missing_api_key"),
        Hostile("malformed JSON without a key on create_api_key", "POST", "/v1/keys",
                no_key_json, frozenset({401}), "missing_api_key"),
        Hostile("malformed JSON with an unknown key", "POST", "/v1/maps",
                {**bad_json, "headers": {**bad_json["headers"], "X-API-Key": "cct_" + "x" * 43}},
                frozenset({401}), "invalid_api_key"),
        Hostile("unknown field on create_map", "POST", "/v1/maps", {"json": {"name": "y", "colour": "red"}},
                frozenset({422}), "validation_error"),
        Hostile("misspelt query filter", "POST", query,
                {"files": {"scan": ("a.bin", _kitti(synthetic_scan(1, n=500)))},
                 "data": {"meta": json.dumps({"filters": {"min_similarty": 0.5}})}},
                frozenset({422}), "validation_error"),
        Hostile("unknown keyframe field", "POST", kf, _kf_meta(robot="r1"), invalid, "validation_error"),
        Hostile("33 tags", "POST", kf, _kf_meta(tags=["t"] * 33), frozenset({422}), "validation_error"),
        Hostile("robot id of 100k characters", "POST", kf, _kf_meta(robot_id="r" * 100_000),
                frozenset({422}), "validation_error"),
        Hostile("metadata over the size limit", "POST", kf, _kf_meta(metadata={"a": "z" * 20_000}),
                frozenset({422}), "validation_error"),
        Hostile("range image of 1e30 m", "POST", kf, _kf_raw(_npy(far)), invalid, "range_out_of_bounds"),
        Hostile("geometry past the stored range encoding", "POST", "/v1/maps",
                {"json": {"name": "far", "geometry": {"beams": 16, "width": 64, "fov_up_deg": 10,
                                                      "fov_down_deg": 20, "max_range": 1e4}}},
                frozenset({422}), "validation_error"),
        Hostile("delete the last admin key", "DELETE", f"/v1/keys/{ADMIN_KEY_ID}", status=frozenset({409}),
                code="last_admin_key"),
        Hostile("snapshot row NaN timestamp", "POST", "/v1/maps/import",
                _row_archive(_row(timestamp=float("nan"))), code="bad_snapshot"),
        Hostile("snapshot row not a rotation", "POST", "/v1/maps/import",
                _row_archive(_row(pose=rotation_x2)), code="bad_snapshot"),
        Hostile("snapshot row 1000 tags", "POST", "/v1/maps/import", _row_archive(_row(tags=["t"] * 1000)),
                code="bad_snapshot"),
        Hostile("snapshot row robot id of 100k characters", "POST", "/v1/maps/import",
                _row_archive(_row(robot_id=_incompressible(100_000))), code="bad_snapshot"),
        Hostile("snapshot row NaN metadata", "POST", "/v1/maps/import",
                _row_archive(_row(metadata={"a": float("nan")})), code="bad_snapshot"),
        Hostile("snapshot row descriptor not unit length", "POST", "/v1/maps/import",
                _row_archive(_row(descriptor=base64.b64encode(np.ones(32, "<f4").tobytes()).decode())),
                code="bad_snapshot"),
        Hostile("snapshot row unknown field", "POST", "/v1/maps/import", _row_archive(_row(colour="red")),
                code="bad_snapshot"),
        Hostile("snapshot description of 100k characters", "POST", "/v1/maps/import",
                _row_archive(_row(), description=_incompressible(100_000)), code="bad_snapshot"),
        Hostile("snapshot closure of a keyframe row past the end", "POST", "/v1/maps/import",
                _closure_archive(_closure(keyframe_row=2)), code="bad_snapshot"),
        Hostile("snapshot closure index over int64", "POST", "/v1/maps/import",
                _closure_archive(_closure(matched_row=2**70)), code="bad_snapshot"),
        Hostile("snapshot closure NaN information", "POST", "/v1/maps/import",
                _closure_archive(_closure(information=[float("nan")] * 36)), code="bad_snapshot"),
        Hostile(f"snapshot closure nested {DEEP_JSON} deep", "POST", "/v1/maps/import",
                _closure_archive(json.dumps(_closure(relative_pose="DEEP")).replace(
                    '"DEEP"', "[" * DEEP_JSON + "]" * DEEP_JSON)), code="bad_snapshot"),
        Hostile("snapshot closure unknown field", "POST", "/v1/maps/import",
                _closure_archive(_closure(colour="red")), code="bad_snapshot"),
    ]


def build_corpus() -> list[Hostile]:
    kf = f"/v1/maps/{MAP}/keyframes"
    query = f"/v1/maps/{MAP}/query"
    good = synthetic_scan(1, n=500)
    nan = np.full((500, 4), np.nan, np.float32)
    inf = np.full((500, 4), np.inf, np.float32)
    zeros = np.zeros((500, 4), np.float32)
    too_many = np.tile(good, (LIMITS["max_points"] // len(good) + 1, 1))
    bomb = gzip.compress(b"\0" * BOMB_BYTES)
    cases = [
        # ---------------------------------------------------------------- KITTI .bin
        Hostile(
            "kitti odd length", "POST", kf, _kf_raw(_kitti(good) + b"\x01\x02\x03"), code="bad_kitti_bin"
        ),
        Hostile("kitti one byte", "POST", kf, _kf_raw(b"\x00"), code="bad_kitti_bin"),
        Hostile("kitti zero points (empty body)", "POST", kf, _kf_raw(b""), code="empty_body"),
        Hostile("kitti all NaN", "POST", kf, _kf_raw(_kitti(nan)), code="empty_scan"),
        Hostile("kitti all inf", "POST", kf, _kf_raw(_kitti(inf)), code="empty_scan"),
        Hostile("kitti all at the origin", "POST", kf, _kf_raw(_kitti(zeros)), code="empty_scan"),
        Hostile(
            "kitti float32 max",
            "POST",
            query,
            _query_raw(_kitti(np.full((64, 4), 3.4e38, np.float32))),
            code="empty_scan",
        ),
        Hostile("kitti over max_points", "POST", kf, _kf_raw(_kitti(too_many)), code="too_many_points"),
        Hostile(
            "kitti float64 (wrong dtype, 2x size)",
            "POST",
            kf,
            _kf_raw(np.ascontiguousarray(nan[:3, :3], dtype="<f8").tobytes()),
            code="bad_kitti_bin",
        ),
        # ---------------------------------------------------------------- .npy
        Hostile(
            "npy complex dtype", "POST", kf, _kf_raw(_npy(np.ones((10, 4), np.complex64))), code="bad_npy"
        ),
        Hostile(
            "npy string dtype", "POST", kf, _kf_raw(_npy(np.array([["a", "b", "c"]] * 4))), code="bad_npy"
        ),
        Hostile("npy bool dtype", "POST", kf, _kf_raw(_npy(np.ones((10, 3), bool))), code="bad_npy"),
        Hostile(
            "npy object (pickle) header",
            "POST",
            kf,
            _kf_raw(_npy_header("|O", (10, 4)) + b"\x80\x04."),
            code="bad_npy",
        ),
        Hostile("npy 3-D array", "POST", kf, _kf_raw(_npy(np.ones((2, 3, 4), np.float32))), code="bad_npy"),
        Hostile(
            "npy absurd claimed point count",
            "POST",
            kf,
            _kf_raw(_npy_header("<f4", (ABSURD_COUNT, 4)) + b"\0" * 64),
        ),
        Hostile(
            "npy absurd claimed range image",
            "POST",
            query,
            _query_raw(_npy_header("<f4", (1 << 20, 1 << 20)) + b"\0" * 64),
        ),
        Hostile("npy truncated data", "POST", kf, _kf_raw(_npy(good)[:-7]), code="bad_npy"),
        Hostile(
            "npy range image with NaN",
            "POST",
            kf,
            _kf_raw(_npy(np.full((16, 64), np.nan, np.float32))),
            code="bad_range_image",
        ),
        Hostile(
            "npy range image of the wrong size",
            "POST",
            kf,
            _kf_raw(_npy(np.ones((16, 63), np.float32))),
            code="range_image_shape",
        ),
        # ---------------------------------------------------------------- PCD
        Hostile(
            "pcd huge header",
            "POST",
            kf,
            _kf_raw(b"# .PCD v0.7\n" + b"# pad\n" * (HEADER_BLOAT // 6), "application/x-pcd"),
            code="bad_pcd",
        ),
        Hostile(
            "pcd absurd POINTS",
            "POST",
            kf,
            _kf_raw(
                _pcd(PCD_OK_HEAD[:5] + [f"POINTS {ABSURD_COUNT}", "DATA binary"], b"\0" * 32),
                "application/x-pcd",
            ),
        ),
        Hostile(
            "pcd absurd COUNT of an extra field",
            "POST",
            kf,
            _kf_raw(
                _pcd(
                    [
                        "FIELDS x y z pad",
                        "SIZE 4 4 4 4",
                        "TYPE F F F F",
                        f"COUNT 1 1 1 {ABSURD_COUNT}",
                        "POINTS 1",
                        "DATA binary",
                    ],
                    b"\0" * 32,
                ),
                "application/x-pcd",
            ),
        ),
        Hostile(
            "pcd negative POINTS",
            "POST",
            kf,
            _kf_raw(_pcd(PCD_OK_HEAD[:5] + ["POINTS -5", "DATA ascii"]), "application/x-pcd"),
            code="bad_pcd",
        ),
        Hostile(
            "pcd binary_compressed",
            "POST",
            kf,
            _kf_raw(_pcd(PCD_OK_HEAD + ["DATA binary_compressed"], b"\0" * 40), "application/x-pcd"),
            code="unsupported_pcd_data",
        ),
        Hostile(
            "pcd binary body short",
            "POST",
            kf,
            _kf_raw(_pcd(PCD_OK_HEAD + ["DATA binary"], b"\0" * 31), "application/x-pcd"),
            code="bad_pcd",
        ),
        Hostile(
            "pcd no x field",
            "POST",
            kf,
            _kf_raw(
                _pcd(["FIELDS a y z", "SIZE 4 4 4", "TYPE F F F", "POINTS 1", "DATA ascii"], b"1 2 3\n"),
                "application/x-pcd",
            ),
            code="bad_pcd",
        ),
        Hostile(
            "pcd non-ASCII header",
            "POST",
            kf,
            _kf_raw("VERSION 0.7\nFIELDS x y z \u00e9\n".encode() + b"DATA ascii\n", "application/x-pcd"),
            code="bad_pcd",
        ),
        # ---------------------------------------------------------------- PLY
        Hostile(
            "ply huge header",
            "POST",
            kf,
            _kf_raw(b"ply\n" + b"comment pad\n" * (HEADER_BLOAT // 12), "application/x-ply"),
            code="bad_ply",
        ),
        Hostile(
            "ply absurd vertex count",
            "POST",
            kf,
            _kf_raw(
                _ply(
                    ["format binary_little_endian 1.0", f"element vertex {ABSURD_COUNT}", *PLY_PROPS],
                    b"\0" * 24,
                ),
                "application/x-ply",
            ),
        ),
        Hostile(
            "ply absurd element before vertex",
            "POST",
            kf,
            _kf_raw(
                _ply(
                    [
                        "format binary_little_endian 1.0",
                        f"element face {ABSURD_COUNT}",
                        "property float a",
                        "element vertex 2",
                        *PLY_PROPS,
                    ],
                    b"\0" * 24,
                ),
                "application/x-ply",
            ),
            code="bad_ply",
        ),
        Hostile(
            "ply big-endian",
            "POST",
            kf,
            _kf_raw(
                _ply(["format binary_big_endian 1.0", "element vertex 1", *PLY_PROPS], b"\0" * 12),
                "application/x-ply",
            ),
            code="unsupported_ply_format",
        ),
        Hostile(
            "ply duplicate vertex property",
            "POST",
            kf,
            _kf_raw(
                _ply(
                    ["format binary_little_endian 1.0", "element vertex 1", *PLY_PROPS, "property float x"],
                    b"\0" * 16,
                ),
                "application/x-ply",
            ),
            code="bad_ply",
        ),
        Hostile(
            "ply duplicate property before vertex",
            "POST",
            kf,
            _kf_raw(
                _ply(
                    [
                        "format binary_little_endian 1.0",
                        "element face 1",
                        "property float a",
                        "property float a",
                        "element vertex 1",
                        *PLY_PROPS,
                    ],
                    b"\0" * 20,
                ),
                "application/x-ply",
            ),
            code="bad_ply",
        ),
        Hostile(
            "ply ascii garbage values",
            "POST",
            kf,
            _kf_raw(
                _ply(["format ascii 1.0", "element vertex 2", *PLY_PROPS], b"1 2 3\nx y z\n"),
                "application/x-ply",
            ),
            code="bad_ply",
        ),
        # ---------------------------------------------------------------- multipart and content types
        Hostile("multipart garbage body", "POST", kf, _multipart(b"\xff\xfe not multipart at all")),
        Hostile("multipart without boundary", "POST", kf, _multipart(b"--XyZ\r\n\r\n--XyZ--\r\n", None)),
        Hostile(
            "multipart unterminated part",
            "POST",
            kf,
            _multipart(
                b'--XyZ\r\nContent-Disposition: form-data; name="scan"; filename="a.bin"\r\n\r\n' + b"\0" * 64
            ),
        ),
        Hostile(
            "multipart no scan part",
            "POST",
            kf,
            {"data": {"meta": _meta()}, "files": {"other": ("a", b"x")}},
            code="missing_scan",
        ),
        Hostile(
            "multipart two scans for one keyframe",
            "POST",
            kf,
            {
                "files": [("scan", ("a.bin", _kitti(good))), ("scan", ("b.bin", _kitti(good)))],
                "data": {"meta": _meta()},
            },
        ),
        Hostile(
            "multipart meta not JSON",
            "POST",
            kf,
            {"files": {"scan": ("a.bin", _kitti(good))}, "data": {"meta": "{pose: nope"}},
        ),
        Hostile(
            "multipart scan .npy name on KITTI bytes",
            "POST",
            kf,
            _kf_file(_kitti(good)[:-4], "a.npy"),
            code="bad_npy",
        ),
        Hostile(
            "text/plain on create_map",
            "POST",
            "/v1/maps",
            {"content": b'{"name": "x"}', "headers": {"Content-Type": "text/plain"}},
        ),
        Hostile(
            "xml on a scan route", "POST", query,
            _query_raw(b"<?xml version='1.0'?><scan/>", "application/xml")
        ),
        Hostile("unknown ?format", "POST", kf, _kf_raw(_kitti(good), format="exe"), code="unknown_format"),
        Hostile(
            "batch as raw body", "POST", kf + "/batch", _kf_raw(_kitti(good)), code="unsupported_media_type"
        ),
        # ---------------------------------------------------------------- JSON bodies
        Hostile(
            "JSON not UTF-8",
            "POST",
            "/v1/maps",
            {"content": b'{"name": "\xff\xfe"}', "headers": {"Content-Type": "application/json"}},
            code="bad_body",
        ),
        Hostile(
            "JSON deeply nested metadata",
            "POST",
            kf,
            {
                "content": (
                    b'{"pose": {"position": [0,0,0]}, "points": [[1,2,3]], "metadata": '
                    + b'{"a": ' * 5000
                    + b"1"
                    + b"}" * 5000
                    + b"}"
                ),
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "JSON oversized",
            "POST",
            "/v1/maps",
            {
                "content": b'{"name": "x", "description": "' + b"a" * (LIMITS["max_body_bytes"] + 1) + b'"}',
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "JSON too many points",
            "POST",
            kf,
            {"json": {"pose": pose_at(0, 0), "points": good[: LIMITS["max_json_points"] + 1, :3].tolist()}},
            code="too_many_points",
        ),
        Hostile(
            "JSON five values per point",
            "POST",
            kf,
            {"json": {"pose": pose_at(0, 0), "points": [[1, 2, 3, 4, 5]]}},
            code="bad_points",
        ),
        Hostile(
            "JSON NaN pose",
            "POST",
            kf,
            {
                "content": b'{"pose": {"position": [NaN, 0, 0]}, "points": [[1, 2, 3]]}',
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "JSON pose not a rotation",
            "POST",
            kf,
            {
                "json": {
                    "pose": {"matrix": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]},
                    "points": [[1, 2, 3]],
                }
            },
        ),
        Hostile(
            "JSON lone surrogate in metadata",
            "POST",
            kf,
            {
                "content": b'{"pose": {"position": [0,0,0]}, "points": [[10, 0, 0]], "tags": ["\\ud800"]}',
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "JSON infinite timestamp",
            "POST",
            kf,
            {
                "content": b'{"pose": {"position": [0,0,0]}, "points": [[10, 0, 0]], "timestamp": 1e999}',
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "JSON infinite query timestamp",
            "POST",
            query,
            {
                "content": b'{"points": [[10, 0, 0]], "timestamp": -1e999}',
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "geometry with infinite range",
            "POST",
            "/v1/maps",
            {
                "content": (
                    b'{"name": "inf", "geometry": {"beams": 16, "width": 64, "fov_up_deg": 10, '
                    b'"fov_down_deg": 20, "max_range": 1e999}}'
                ),
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "JSON NaN in metadata",
            "POST",
            kf,
            {
                "content": b'{"pose": {"position": [0,0,0]}, "points": [[10, 0, 0]], "metadata": {"a": NaN}}',
                "headers": {"Content-Type": "application/json"},
            },
        ),
        Hostile(
            "query k absurd",
            "POST",
            query,
            {"files": {"scan": ("a.bin", _kitti(good))}, "data": {"meta": json.dumps({"k": 10**9})}},
            code="k_too_large",
        ),
        Hostile(
            "query exclude_ids too long",
            "POST",
            query,
            {
                "files": {"scan": ("a.bin", _kitti(good))},
                "data": {"meta": json.dumps({"filters": {"exclude_ids": list(range(10_001))}})},
            },
        ),
        # ---------------------------------------------------------------- names and paths
        Hostile("map name path traversal", "POST", "/v1/maps", {"json": {"name": "../../etc/passwd"}}),
        Hostile("map name unicode", "POST", "/v1/maps", {"json": {"name": "karte-\u00fc\u202e"}}),
        Hostile("map name NUL", "POST", "/v1/maps", {"json": {"name": "a\u0000b"}}),
        Hostile("map name too long", "POST", "/v1/maps", {"json": {"name": "a" * 64}}),
        Hostile(
            "encoded traversal in the path", "GET", "/v1/maps/..%2F..%2Fetc%2Fpasswd", status=frozenset({404})
        ),
        Hostile("unicode map in the path", "GET", "/v1/maps/%F0%9F%92%A5", status=frozenset({404})),
        Hostile("keyframe id not a number", "GET", f"/v1/maps/{MAP}/keyframes/1%3B%20DROP%20TABLE"),
        Hostile("keyframe id over int64", "GET", f"/v1/maps/{MAP}/keyframes/{2**70}"),
        Hostile("forged cursor", "GET", f"/v1/maps/{MAP}/keyframes", {"params": {"cursor": "kf:1 OR 1=1"}}),
        Hostile("API key of non-ASCII bytes", "GET", "/v1/maps", {"headers": {"X-API-Key": b"cct_\xff\xfe"}},
                status=frozenset({401}), code="invalid_api_key"),
        Hostile("API key of 4 KiB", "GET", "/v1/maps", {"headers": {"X-API-Key": "k" * (4 << 10)}},
                status=frozenset({401}), code="invalid_api_key"),
        # past Settings.max_header_bytes (16 KiB): 431 whether the headers arrive in one TCP segment (the
        # request guard) or in several (h11's incomplete-event limit, answered by service/server.py)
        Hostile("API key of 64 KiB", "GET", "/v1/maps", {"headers": {"X-API-Key": "k" * (64 << 10)}},
                status=frozenset({431}), code="headers_too_large"),
        Hostile("headers of 20 KiB", "GET", "/v1/maps",
                {"headers": {f"X-Pad-{i}": "p" * 1000 for i in range(20)}},
                status=frozenset({431}), code="headers_too_large"),
        Hostile(
            "forged cursor: unicode digit",
            "GET",
            f"/v1/maps/{MAP}/keyframes",
            {"params": {"cursor": _cursor("kf:\u00b2")}},
            code="bad_cursor",
        ),
        Hostile(
            "forged cursor: over int64",
            "GET",
            f"/v1/maps/{MAP}/keyframes",
            {"params": {"cursor": _cursor(f"kf:{2**70}")}},
            code="bad_cursor",
        ),
        Hostile("api key id over int64", "DELETE", f"/v1/keys/{2**64}"),
        # ---------------------------------------------------------------- snapshot archives
        Hostile(
            "snapshot ../ member",
            "POST",
            "/v1/maps/import",
            _import(_tar_gz([_member("../manifest.json", _manifest())])),
            code="unsafe_archive_path",
        ),
        Hostile(
            "snapshot absolute member",
            "POST",
            "/v1/maps/import",
            _import(_tar_gz([_member("/etc/manifest.json", _manifest())])),
            code="unsafe_archive_path",
        ),
        Hostile(
            "snapshot symlink member",
            "POST",
            "/v1/maps/import",
            _import(_tar_gz([_member("manifest.json", kind=tarfile.SYMTYPE, link="/etc/passwd")])),
            code="bad_snapshot",
        ),
        Hostile(
            "snapshot device member",
            "POST",
            "/v1/maps/import",
            _import(_tar_gz([_member("keyframes.jsonl", kind=tarfile.CHRTYPE)])),
            code="bad_snapshot",
        ),
        Hostile(
            "snapshot decompression bomb",
            "POST",
            "/v1/maps/import",
            _import(_tar_gz([_member("keyframes.jsonl", b"\0" * BOMB_BYTES)])),
            code="decompression_bomb",
        ),
        Hostile("snapshot gzip bomb without tar", "POST", "/v1/maps/import", _import(bomb)),
        Hostile(
            "snapshot member claims a huge size",
            "POST",
            "/v1/maps/import",
            _import(_huge_size_member()),
            code="snapshot_too_large",
        ),
        Hostile(
            "snapshot not gzip",
            "POST",
            "/v1/maps/import",
            _import(b"PK\x03\x04 zip, not tar"),
            code="bad_snapshot",
        ),
        Hostile(
            "snapshot duplicate members",
            "POST",
            "/v1/maps/import",
            _import(_tar_gz([_member("manifest.json", _manifest()), _member("manifest.json", _manifest())])),
            code="bad_snapshot",
        ),
        Hostile(
            "snapshot traversal map name",
            "POST",
            "/v1/maps/import",
            _import(
                _tar_gz(
                    [_member("manifest.json", _manifest(name="../../x")), _member("keyframes.jsonl", b"")]
                )
            ),
            code="bad_map_name",
        ),
        Hostile(
            "snapshot absurd geometry",
            "POST",
            "/v1/maps/import",
            _import(
                _tar_gz(
                    [
                        _member("manifest.json", _manifest(geometry={"beams": 10**9, "width": -1})),
                        _member("keyframes.jsonl", b""),
                    ]
                )
            ),
        ),
        Hostile(
            "snapshot non-finite descriptor row",
            "POST",
            "/v1/maps/import",
            _import(
                _tar_gz(
                    [
                        _member("manifest.json", _manifest().replace(b'"keyframes": 0', b'"keyframes": 1')),
                        _member("keyframes.jsonl", _bad_row()),
                    ]
                )
            ),
        ),
        Hostile(
            "snapshot over the body limit",
            "POST",
            "/v1/maps/import",
            _import(b"\x1f\x8b" + b"\0" * LIMITS["max_import_bytes"]),
            code="body_too_large",
        ),
        *_hardening_cases(kf, query),
        *_pointcloud2_cases(kf, query, good),
    ]
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise ValueError("duplicate case names in the hostile corpus")
    return cases


def _pointcloud2_cases(kf: str, query: str, good: np.ndarray) -> list[Hostile]:
    """ROS 2 PointCloud2 messages in CDR bytes (model/ros2_cdr.py, model/pointcloud2.py)."""
    media = "application/x-ros2-pointcloud2"
    cloud = make_cloud(good)
    msg = serialize_pointcloud2(cloud)
    no_z = replace(cloud, fields=tuple(f for f in cloud.fields if f.name != "z"))
    past_step = replace(cloud, fields=(*cloud.fields[:2], PointField("z", cloud.point_step - 2, 7)))
    bad_type = replace(cloud, fields=(*cloud.fields[:2], PointField("z", 8, 9)))
    absurd = replace(cloud, width=ABSURD_COUNT // 10**4, height=10**4)
    nan = np.full((64, 4), np.nan, np.float32)
    nan[:, 3] = 1.0
    return [
        Hostile("pointcloud2 not CDR", "POST", kf, _kf_raw(b"not a ROS message", media),
                code="bad_pointcloud2"),
        Hostile("pointcloud2 empty", "POST", kf, _kf_raw(b"\x00\x01", media), code="bad_pointcloud2"),
        Hostile("pointcloud2 truncated", "POST", kf, _kf_raw(msg[: len(msg) // 2], media),
                code="bad_pointcloud2"),
        Hostile("pointcloud2 no z field", "POST", kf, _kf_raw(serialize_pointcloud2(no_z), media),
                code="bad_pointcloud2"),
        Hostile("pointcloud2 field past point_step", "POST", query,
                _query_raw(serialize_pointcloud2(past_step), media), code="bad_pointcloud2"),
        Hostile("pointcloud2 unknown datatype", "POST", kf,
                _kf_raw(serialize_pointcloud2(bad_type), media), code="bad_pointcloud2"),
        Hostile("pointcloud2 data shorter than height x row_step", "POST", kf,
                _kf_raw(serialize_pointcloud2(replace(cloud, height=2)), media), code="bad_pointcloud2"),
        Hostile("pointcloud2 row_step under width x point_step", "POST", kf,
                _kf_raw(serialize_pointcloud2(replace(cloud, row_step=cloud.row_step - 1)), media),
                code="bad_pointcloud2"),
        Hostile("pointcloud2 absurd width", "POST", kf,
                _kf_raw(serialize_pointcloud2(absurd), media), code="too_many_points"),
        Hostile("pointcloud2 absurd string length", "POST", kf,
                _kf_raw(msg[:12] + (2**31).to_bytes(4, "little") + msg[16:], media), code="bad_pointcloud2"),
        Hostile("pointcloud2 organised, all NaN", "POST", kf,
                _kf_raw(serialize_pointcloud2(make_cloud(nan, height=4)), media), code="empty_scan"),
    ]


def _huge_size_member() -> bytes:
    """A valid manifest member, then a tar header claiming a 1 TB member with nothing behind it: refused
    from the header alone, nothing read."""
    info, data = _member("manifest.json", _manifest())
    padded = data + b"\0" * (-len(data) % tarfile.BLOCKSIZE)
    huge = tarfile.TarInfo("keyframes.jsonl")
    huge.size = 10**12
    return gzip.compress(
        info.tobuf(format=tarfile.GNU_FORMAT) + padded + huge.tobuf(format=tarfile.GNU_FORMAT)
    )


def _bad_row() -> bytes:
    nan_desc = base64.b64encode(np.full(32, np.nan, "<f4").tobytes()).decode()
    row = {
        "pose": np.eye(4).reshape(-1).tolist(),
        "timestamp": 0.0,
        "robot_id": "",
        "session_id": "",
        "tags": [],
        "metadata": {},
        "descriptor": nan_desc,
        "column_features": base64.b64encode(b"x").decode(),
        "range_image": None,
        "model_checksum": "0" * 64,
    }
    return (json.dumps(row) + "\n").encode()
