"""Map snapshots: a gzip'd tar of ``manifest.json`` and ``keyframes.jsonl`` (one row per line, blobs base64).

Import reads the archive as a stream and trusts nothing: only those two member names, regular files
only (no links, devices, directories), no absolute or ``..`` paths, a cap on the total uncompressed size
and on the ratio to the compressed size (decompression bombs), and every row is validated before the
first write, by the API's own rules (service/validation.py, ``MapCreate``): an import never writes what
the API would refuse.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import re
import tarfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import PurePosixPath
from typing import Any

import numpy as np
from pydantic import ValidationError

from model.range_image import LidarSpec
from service import codec
from service.config import Settings
from service.errors import ApiError, validation_detail
from service.schemas import MAP_NAME_PATTERN, MapCreate
from service.store.base import KeyframeRecord, MapSnapshotRows, NewKeyframe
from service.validation import (
    InvalidRow,
    RowLimits,
    check_descriptor,
    check_pose,
    check_range_image,
    check_row,
)

SNAPSHOT_FORMAT = "cctnet-map-snapshot"
SNAPSHOT_VERSION = 1
MANIFEST = "manifest.json"
ROWS = "keyframes.jsonl"
MEMBERS = (MANIFEST, ROWS)
_MAP_FIELDS = ("name", "geometry", "index_kind", "description", "keep_range_images", "model_checksum")
_ROW_FIELDS = frozenset({"pose", "timestamp", "robot_id", "session_id", "tags", "metadata", "descriptor",
                         "column_features", "range_image", "model_checksum"})
CHECKSUM_PATTERN = r"^[0-9a-f]{64}$"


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


def _blob(value: Any, field: str, optional: bool = False) -> bytes | None:
    if value is None and optional:
        return None
    if not isinstance(value, str):
        raise InvalidRow(field, "must be a base64 string")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidRow(field, "is not valid base64") from exc


@dataclass(frozen=True)
class ImportTarget:
    """What an import is checked against: the server's limits and loaded model."""

    settings: Settings
    model_checksum: str
    descriptor_dim: int
    feature_channels: int  # rows of a keyframe's column features (the model's d_model)
    check_geometry: Callable[[LidarSpec], None]  # raises ApiError when the model cannot take the sensor
    image_spec: Callable[[LidarSpec], LidarSpec]  # the geometry of the range images a map of it keeps


@dataclass(frozen=True)
class ImportPlan:
    """A validated snapshot, ready for one ``MapStore.create_map`` call."""

    name: str
    spec: LidarSpec
    index_kind: str
    description: str
    keep_range_images: bool
    store_column_features: bool
    model_checksum: str
    keyframes: list[NewKeyframe]


def prepare_import(archive: bytes, name: str | None, target: ImportTarget) -> ImportPlan:
    """Unpack and validate a whole snapshot (CPU-bound: run it in a thread). Raises ApiError (4xx)."""
    settings = target.settings
    members = read_members(archive, settings.max_snapshot_bytes, settings.max_snapshot_ratio)
    manifest = _manifest(members)
    m = manifest["map"]
    map_name = name or m["name"]
    if not isinstance(map_name, str) or not re.fullmatch(MAP_NAME_PATTERN, map_name):
        raise ApiError(422, "bad_map_name", f"map name {map_name!r} is not valid; pass ?name=")
    try:  # the rules of POST /v1/maps
        fields = MapCreate.model_validate({
            "name": map_name, "geometry": m["geometry"], "index_kind": m["index_kind"],
            "description": m["description"], "keep_range_images": m["keep_range_images"],
            "store_column_features": m.get("store_column_features", True)})
        if fields.geometry is None:
            raise ValueError("geometry: must be an object")
        spec = LidarSpec(**fields.geometry.model_dump())
    except ValidationError as exc:
        raise _bad(f"manifest.json map: {validation_detail(exc)}") from exc
    except (TypeError, ValueError) as exc:
        raise _bad(f"invalid geometry: {exc}") from exc
    target.check_geometry(spec)
    checksum = m["model_checksum"]
    if not isinstance(checksum, str) or not re.fullmatch(CHECKSUM_PATTERN, checksum):
        raise _bad("manifest.json map: model_checksum must be a sha256 in hex")
    same_model = checksum == target.model_checksum
    # stored images: the kept geometry's shape (the model's, for a resampled sensor), the sensor's ranges
    stored = replace(target.image_spec(spec), max_range=spec.max_range)
    rows = _RowReader(settings.row_limits(), stored, fields.keep_range_images, checksum,
                      target.descriptor_dim if same_model else None,
                      (target.feature_channels, stored.width) if same_model else None)
    try:
        lines = members[ROWS].decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise _bad("keyframes.jsonl is not UTF-8") from exc
    frames = []
    for line, text in enumerate(lines):
        if not text.strip():
            continue
        try:
            frames.append(rows.read(text))
        except InvalidRow as exc:
            raise _bad(f"row {line} of keyframes.jsonl: {exc}") from exc
    if manifest.get("keyframes") != len(frames):
        raise _bad(f"manifest.json promises {manifest.get('keyframes')} keyframes, "
                   f"the archive has {len(frames)}")
    return ImportPlan(name=map_name, spec=spec, index_kind=fields.index_kind, description=fields.description,
                      keep_range_images=fields.keep_range_images,
                      store_column_features=fields.store_column_features, model_checksum=checksum,
                      keyframes=frames)


def _manifest(members: dict[str, bytes]) -> dict[str, Any]:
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
    return manifest


@dataclass
class _RowReader:
    """One keyframes.jsonl row -> NewKeyframe, by service/validation.py's rules (raises InvalidRow)."""

    limits: RowLimits
    spec: LidarSpec
    keep_range_images: bool
    model_checksum: str
    descriptor_dim: int | None  # None: another model's map; its rows must agree with each other
    feature_shape: tuple[int, int] | None  # None: another model's features, replaced by the re-embed

    def read(self, text: str) -> NewKeyframe:
        try:
            row = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            raise InvalidRow("row", f"is not JSON: {exc}") from exc
        if not isinstance(row, dict):
            raise InvalidRow("row", "must be a JSON object")
        missing = sorted(_ROW_FIELDS - {"range_image"} - set(row))
        unknown = sorted(set(row) - _ROW_FIELDS)
        if missing or unknown:
            raise InvalidRow("row", f"missing fields {missing}, unknown fields {unknown}")
        pose = check_pose(row["pose"])
        check_row(pose, row["timestamp"], row["robot_id"], row["session_id"], row["tags"], row["metadata"],
                  self.limits)
        if row["model_checksum"] != self.model_checksum:
            raise InvalidRow("model_checksum", "differs from the manifest's")
        raw = _blob(row["descriptor"], "descriptor") or b""
        if len(raw) % 4:
            raise InvalidRow("descriptor", "is not float32 data")
        descriptor = np.frombuffer(raw, dtype="<f4").copy()
        check_descriptor(descriptor, self.descriptor_dim)
        self.descriptor_dim = len(descriptor)
        features = _blob(row["column_features"], "column_features") or b""
        image = _blob(row.get("range_image"), "range_image", optional=True)
        if image is not None and not self.keep_range_images:
            raise InvalidRow("range_image", "the map keeps no range images")
        if not features and image is None:
            raise InvalidRow("column_features", "empty, and there is no range image to recompute them")
        try:
            if features:
                feat = codec.decode_features(features)
                if not np.isfinite(feat).all():
                    raise InvalidRow("column_features", "must be finite")
                if self.feature_shape is not None and feat.shape != self.feature_shape:
                    raise InvalidRow("column_features", f"are {feat.shape}, the model makes "
                                                        f"{self.feature_shape}")
            if image is not None:
                check_range_image(codec.decode_range_image(image), self.spec.shape, self.spec.max_range)
        except codec.CodecError as exc:
            raise InvalidRow("column_features" if features else "range_image", str(exc)) from exc
        return NewKeyframe(pose=pose, timestamp=float(row["timestamp"]), robot_id=row["robot_id"],
                           session_id=row["session_id"], tags=list(row["tags"]), metadata=row["metadata"],
                           descriptor=descriptor, column_features=features, range_image=image,
                           model_checksum=row["model_checksum"])
