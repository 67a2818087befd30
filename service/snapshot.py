"""Map snapshots: a gzip'd tar of ``manifest.json`` and ``keyframes.jsonl`` (one row per line, blobs base64).

Import reads the archive as a stream and trusts nothing: only those two member names, regular files
only (no links, devices, directories), no absolute or ``..`` paths, a cap on the total uncompressed size
and on the ratio to the compressed size (decompression bombs), and every row is validated before the
first write.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import tarfile
from dataclasses import dataclass
from pathlib import PurePosixPath
from typing import Any

import numpy as np

from service import codec
from service.errors import ApiError
from service.store.base import KeyframeRecord, MapSnapshotRows, NewKeyframe

SNAPSHOT_FORMAT = "cctnet-map-snapshot"
SNAPSHOT_VERSION = 1
MANIFEST = "manifest.json"
ROWS = "keyframes.jsonl"
MEMBERS = (MANIFEST, ROWS)
_MAP_FIELDS = ("name", "geometry", "index_kind", "description", "keep_range_images", "model_checksum")


def _b64(data: bytes | None) -> str | None:
    return None if data is None else base64.b64encode(data).decode("ascii")


def _row(kf: KeyframeRecord, features: bytes, image: bytes | None) -> dict[str, Any]:
    return {"pose": kf.pose.reshape(-1).tolist(), "timestamp": kf.timestamp, "robot_id": kf.robot_id,
            "session_id": kf.session_id, "tags": kf.tags, "metadata": kf.metadata,
            "descriptor": _b64(np.asarray(kf.descriptor, dtype="<f4").tobytes()),
            "column_features": _b64(features), "range_image": _b64(image),
            "model_checksum": kf.model_checksum}


def build_snapshot(rows: MapSnapshotRows) -> bytes:
    m = rows.map
    manifest = {"format": SNAPSHOT_FORMAT, "version": SNAPSHOT_VERSION, "keyframes": len(rows.keyframes),
                "map": {"name": m.name, "geometry": m.geometry, "index_kind": m.index_kind,
                        "description": m.description, "keep_range_images": m.keep_range_images,
                        "store_column_features": m.store_column_features,
                        "model_checksum": m.model_checksum}}
    lines = "".join(json.dumps(_row(*r)) + "\n" for r in rows.keyframes).encode()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in ((MANIFEST, json.dumps(manifest, indent=1).encode()), (ROWS, lines)):
            info = tarfile.TarInfo(name)
            info.size = len(data)
            info.mode = 0o644
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()


@dataclass(frozen=True)
class ImportedMap:
    map: dict[str, Any]
    keyframes: list[NewKeyframe]


def _bad(detail: str) -> ApiError:
    return ApiError(400, "bad_snapshot", detail)


def read_members(archive: bytes, max_bytes: int, max_ratio: float) -> dict[str, bytes]:
    """The archive's two members, with every safety check; raises ApiError."""
    out: dict[str, bytes] = {}
    total = 0
    try:
        with tarfile.open(fileobj=io.BytesIO(archive), mode="r|*") as tar:
            for member in tar:
                path = PurePosixPath(member.name)
                if path.is_absolute() or ".." in path.parts or "\\" in member.name:
                    raise ApiError(400, "unsafe_archive_path", f"archive member {member.name!r} escapes the "
                                                               "archive")
                if not member.isfile():
                    raise _bad(f"archive member {member.name!r} is not a regular file")
                name = str(path)
                if name not in MEMBERS or name in out:
                    raise _bad(f"unexpected archive member {member.name!r}; a snapshot holds "
                               f"{' and '.join(MEMBERS)} once each")
                total += member.size
                if total > max_bytes:
                    raise ApiError(413, "snapshot_too_large", f"the archive unpacks to more than {max_bytes} "
                                                              "bytes")
                if total > max_ratio * max(len(archive), 1):
                    raise ApiError(413, "decompression_bomb", f"the archive unpacks to over {max_ratio:g} "
                                                              "times its size")
                handle = tar.extractfile(member)
                if handle is None:  # pragma: no cover - isfile() above
                    raise _bad(f"cannot read {member.name!r}")
                data = handle.read(member.size + 1)
                if len(data) != member.size:
                    raise _bad(f"archive member {member.name!r} is truncated")
                out[name] = data
    except (tarfile.TarError, EOFError, OSError, ValueError) as exc:
        raise _bad(f"not a readable tar archive: {exc}") from exc
    missing = [m for m in MEMBERS if m not in out]
    if missing:
        raise _bad(f"the archive lacks {', '.join(missing)}")
    return out


def _blob(value: Any, field: str, line: int, optional: bool = False) -> bytes | None:
    if value is None and optional:
        return None
    if not isinstance(value, str):
        raise _bad(f"row {line}: {field} must be a base64 string")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise _bad(f"row {line}: {field} is not valid base64") from exc


def check_blob_shapes(imported: ImportedMap, image_shape: tuple[int, int],
                      feature_shape: tuple[int, int] | None) -> None:
    """Refuse rows whose range image does not match the map's geometry, or whose column features do not
    match the loaded model (``feature_shape`` None: another model, the map is re-embedded before use)."""
    for line, frame in enumerate(imported.keyframes):
        if frame.range_image is not None and codec.blob_shape(frame.range_image) != image_shape:
            raise _bad(f"row {line}: range image is {codec.blob_shape(frame.range_image)}, the map's "
                       f"geometry makes {image_shape}")
        if feature_shape is not None and frame.column_features and \
                codec.blob_shape(frame.column_features) != feature_shape:
            raise _bad(f"row {line}: column features are {codec.blob_shape(frame.column_features)}, the "
                       f"model makes {feature_shape}")


def parse_snapshot(members: dict[str, bytes], descriptor_dim: int | None) -> ImportedMap:
    """Validate the manifest and every row. ``descriptor_dim`` is checked when the model matches."""
    try:
        manifest = json.loads(members[MANIFEST])
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _bad(f"manifest.json is not JSON: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != SNAPSHOT_FORMAT:
        raise _bad(f"manifest.json is not a {SNAPSHOT_FORMAT}")
    if manifest.get("version") != SNAPSHOT_VERSION:
        raise _bad(f"snapshot version {manifest.get('version')!r}, this service reads {SNAPSHOT_VERSION}")
    m = manifest.get("map")
    if not isinstance(m, dict) or any(f not in m for f in _MAP_FIELDS):
        raise _bad(f"manifest.json map needs {', '.join(_MAP_FIELDS)}")
    try:
        lines = members[ROWS].decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise _bad("keyframes.jsonl is not UTF-8") from exc
    frames = []
    for line, text in enumerate(lines):
        if not text.strip():
            continue
        try:
            row = json.loads(text)
            pose = np.asarray(row["pose"], dtype=np.float64)
            descriptor = np.frombuffer(_blob(row["descriptor"], "descriptor", line) or b"", dtype="<f4")
            features = _blob(row["column_features"], "column_features", line) or b""
            image = _blob(row.get("range_image"), "range_image", line, optional=True)
            if features:
                codec.decode_features(features)
            elif image is None:
                raise _bad(f"row {line}: neither column features nor a range image")
            if image is not None:
                codec.decode_range_image(image)
            frame = NewKeyframe(pose=pose.reshape(4, 4), timestamp=float(row["timestamp"]),
                                robot_id=str(row["robot_id"]), session_id=str(row["session_id"]),
                                tags=[str(t) for t in row["tags"]], metadata=dict(row["metadata"]),
                                descriptor=descriptor.copy(), column_features=features, range_image=image,
                                model_checksum=str(row["model_checksum"]))
        except ApiError:
            raise
        except (KeyError, TypeError, ValueError, codec.CodecError) as exc:
            raise _bad(f"row {line} of keyframes.jsonl is invalid: {exc}") from exc
        if not np.isfinite(frame.pose).all() or not np.isfinite(frame.descriptor).all():
            raise _bad(f"row {line}: non-finite pose or descriptor")
        if descriptor_dim is not None and len(frame.descriptor) != descriptor_dim:
            raise _bad(f"row {line}: descriptor has {len(frame.descriptor)} values, the model makes "
                       f"{descriptor_dim}")
        frames.append(frame)
    if manifest.get("keyframes") != len(frames):
        raise _bad(f"manifest.json promises {manifest.get('keyframes')} keyframes, "
                   f"the archive has {len(frames)}")
    return ImportedMap(map=m, keyframes=frames)
