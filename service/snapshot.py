"""Map snapshots: a gzip'd tar of ``manifest.json``, ``keyframes.jsonl`` (one row per line, blobs base64) and
``closures.jsonl`` (the map's loop closures, one per line).

A closure row names its two keyframes by their 0-based row index in keyframes.jsonl (``keyframe_row``:
the new keyframe of the localize call, ``matched_row``: the older one it matched), because an import
gives the keyframes new ids. Version 2 archives may hold closures.jsonl (absent: none) and say how many
rows it has in the manifest's ``closures``; version 1 archives (two members, no closures) still import.

Import reads the archive as a stream and trusts nothing: only those member names, regular files
only (no links, devices, directories), no absolute or ``..`` paths, a cap on the total uncompressed size
and on the ratio to the compressed size (decompression bombs), and every row is validated before the
first write, by the API's own rules (service/validation.py, ``MapCreate``): an import never writes what
the API would refuse. The keyframes and closures are then written with the map in one transaction
(``MapStore.create_map``).
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import math
import re
import tarfile
from collections.abc import Callable, Sequence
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
from service.store.base import ClosureRecord, KeyframeRecord, MapSnapshotRows, NewClosure, NewKeyframe
from service.validation import (
    InvalidRow,
    RowLimits,
    check_descriptor,
    check_pose,
    check_range_image,
    check_row,
)

SNAPSHOT_FORMAT = "cctnet-map-snapshot"
SNAPSHOT_VERSION = 2  # what build_snapshot writes: 1 plus closures.jsonl and the manifest's "closures"
READ_VERSIONS = (1, 2)
MANIFEST = "manifest.json"
ROWS = "keyframes.jsonl"
CLOSURES = "closures.jsonl"
MEMBERS = (MANIFEST, ROWS)  # required
OPTIONAL_MEMBERS = (CLOSURES,)  # version 2 only
_MAP_FIELDS = ("name", "geometry", "index_kind", "description", "keep_range_images", "model_checksum")
_ROW_FIELDS = frozenset({"pose", "timestamp", "robot_id", "session_id", "tags", "metadata", "descriptor",
                         "column_features", "range_image", "model_checksum"})
CHECKSUM_PATTERN = r"^[0-9a-f]{64}$"
_CLOSURE_FIELDS = frozenset({"keyframe_row", "matched_row", "relative_pose", "information", "yaw_deg",
                             "verified_overlap", "fitness_rmse_m", "similarity"})
# Slack of the checks on a closure row: its information must be symmetric and positive semi-definite to
# this share of its largest entry, its yaw_deg its relative pose's own rotation about z to this many
# degrees (the service writes both exactly; a hand-made archive may round them).
INFORMATION_TOLERANCE = 1e-6
YAW_TOLERANCE_DEG = 1e-3


def _b64(data: bytes | None) -> str | None:
    return None if data is None else base64.b64encode(data).decode("ascii")


def _row(kf: KeyframeRecord, features: bytes, image: bytes | None) -> dict[str, Any]:
    return {"pose": kf.pose.reshape(-1).tolist(), "timestamp": kf.timestamp, "robot_id": kf.robot_id,
            "session_id": kf.session_id, "tags": kf.tags, "metadata": kf.metadata,
            "descriptor": _b64(np.asarray(kf.descriptor, dtype="<f4").tobytes()),
            "column_features": _b64(features), "range_image": _b64(image),
            "model_checksum": kf.model_checksum}


def _closure_row(c: ClosureRecord, row_of: dict[int, int]) -> dict[str, Any]:
    return {"keyframe_row": row_of[c.keyframe_id], "matched_row": row_of[c.matched_id],
            "relative_pose": np.asarray(c.relative_pose, dtype=np.float64).reshape(-1).tolist(),
            "information": np.asarray(c.information, dtype=np.float64).reshape(-1).tolist(),
            "yaw_deg": c.yaw_deg, "verified_overlap": c.verified_overlap, "fitness_rmse_m": c.fitness_rmse_m,
            "similarity": c.similarity}


def build_snapshot(rows: MapSnapshotRows, closures: Sequence[ClosureRecord] = ()) -> bytes:
    """The archive of ``rows`` and the map's ``closures``. A closure naming a keyframe that ``rows`` lacks
    (recorded after the keyframes were read) is left out: the archive is the map as of ``rows``."""
    m = rows.map
    row_of = {kf.id: i for i, (kf, _, _) in enumerate(rows.keyframes)}
    kept = [c for c in closures if c.keyframe_id in row_of and c.matched_id in row_of]
    manifest = {"format": SNAPSHOT_FORMAT, "version": SNAPSHOT_VERSION, "keyframes": len(rows.keyframes),
                "closures": len(kept),
                "map": {"name": m.name, "geometry": m.geometry, "index_kind": m.index_kind,
                        "description": m.description, "keep_range_images": m.keep_range_images,
                        "store_column_features": m.store_column_features,
                        "model_checksum": m.model_checksum}}
    lines = "".join(json.dumps(_row(*r)) + "\n" for r in rows.keyframes).encode()
    closure_lines = "".join(json.dumps(_closure_row(c, row_of)) + "\n" for c in kept).encode()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in ((MANIFEST, json.dumps(manifest, indent=1).encode()), (ROWS, lines),
                           (CLOSURES, closure_lines)):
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
    """The archive's members (the two required ones and the optional), with every safety check; raises
    ApiError."""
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
                if name not in MEMBERS + OPTIONAL_MEMBERS or name in out:
                    raise _bad(f"unexpected archive member {member.name!r}; a snapshot holds "
                               f"{' and '.join(MEMBERS)} (and optionally {', '.join(OPTIONAL_MEMBERS)}) "
                               "once each")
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
    # keyframe_id and matched_id are row indices into keyframes (MapStore.create_map resolves them)
    closures: list[NewClosure]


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
    closures = _read_closures(members, manifest, len(frames))
    return ImportPlan(name=map_name, spec=spec, index_kind=fields.index_kind, description=fields.description,
                      keep_range_images=fields.keep_range_images,
                      store_column_features=fields.store_column_features, model_checksum=checksum,
                      keyframes=frames, closures=closures)


def _read_closures(members: dict[str, bytes], manifest: dict[str, Any], frames: int) -> list[NewClosure]:
    """closures.jsonl's rows (none for a version 1 archive or an absent member), each validated."""
    if manifest["version"] == 1:
        if CLOSURES in members:
            raise _bad(f"a version 1 snapshot holds no {CLOSURES}")
        return []
    try:
        lines = members.get(CLOSURES, b"").decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise _bad(f"{CLOSURES} is not UTF-8") from exc
    out = []
    for line, text in enumerate(lines):
        if not text.strip():
            continue
        try:
            out.append(read_closure(text, frames))
        except InvalidRow as exc:
            raise _bad(f"row {line} of {CLOSURES}: {exc}") from exc
    promised = manifest.get("closures")
    if isinstance(promised, bool) or not isinstance(promised, int):
        raise _bad("manifest.json of a version 2 snapshot needs closures, the count of closures.jsonl's rows")
    if promised != len(out):
        raise _bad(f"manifest.json promises {promised} closures, the archive has {len(out)}")
    return out


def _manifest(members: dict[str, bytes]) -> dict[str, Any]:
    try:
        manifest = json.loads(members[MANIFEST])
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _bad(f"manifest.json is not JSON: {exc}") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != SNAPSHOT_FORMAT:
        raise _bad(f"manifest.json is not a {SNAPSHOT_FORMAT}")
    version = manifest.get("version")
    if isinstance(version, bool) or version not in READ_VERSIONS:
        raise _bad(f"snapshot version {version!r}, this service reads "
                   f"{' and '.join(map(str, READ_VERSIONS))}")
    m = manifest.get("map")
    if not isinstance(m, dict) or any(f not in m for f in _MAP_FIELDS):
        raise _bad(f"manifest.json map needs {', '.join(_MAP_FIELDS)}")
    return manifest


def _json_row(text: str, required: frozenset[str], allowed: frozenset[str]) -> dict[str, Any]:
    """One JSON-lines row: an object with every ``required`` field and none outside ``allowed``."""
    try:
        row = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise InvalidRow("row", f"is not JSON: {exc}") from exc
    if not isinstance(row, dict):
        raise InvalidRow("row", "must be a JSON object")
    missing = sorted(required - set(row))
    unknown = sorted(set(row) - allowed)
    if missing or unknown:
        raise InvalidRow("row", f"missing fields {missing}, unknown fields {unknown}")
    return row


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
        row = _json_row(text, _ROW_FIELDS - {"range_image"}, _ROW_FIELDS)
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


def _number(value: Any, field: str, low: float = -math.inf, high: float = math.inf) -> float:
    """A finite JSON number in [low, high] (not a bool, not a string)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidRow(field, "must be a finite number")
    if not low <= value <= high:
        raise InvalidRow(field, f"{value!r} is outside [{low:g}, {high:g}]")
    return float(value)


def _matrix(value: Any, field: str, n: int) -> np.ndarray:
    """An n x n matrix of finite JSON numbers, row-major: a flat list of n*n or n lists of n."""
    if isinstance(value, list) and len(value) == n and all(isinstance(r, list) for r in value):
        flat = [v for r in value for v in r] if all(len(r) == n for r in value) else None
    else:
        flat = value if isinstance(value, list) and len(value) == n * n else None
    if flat is None:
        raise InvalidRow(field, f"must be a {n}x{n} matrix (n lists of {n} numbers, or {n * n} numbers)")
    if any(isinstance(v, bool) or not isinstance(v, int | float) for v in flat):
        raise InvalidRow(field, "must hold numbers only")
    m = np.asarray(flat, dtype=np.float64).reshape(n, n)
    if not np.isfinite(m).all():
        raise InvalidRow(field, "must hold finite numbers only (no NaN or Infinity)")
    return m


def _row_index(value: Any, field: str, frames: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidRow(field, "must be an integer row index into keyframes.jsonl")
    if not 0 <= value < frames:
        raise InvalidRow(field, f"{value} is not a row of keyframes.jsonl (it has {frames} rows)")
    return value


def read_closure(text: str, frames: int) -> NewClosure:
    """One closures.jsonl row -> NewClosure whose keyframe_id and matched_id are row indices into the
    archive's ``frames`` keyframes (raises InvalidRow naming the field)."""
    row = _json_row(text, _CLOSURE_FIELDS, _CLOSURE_FIELDS)
    new = _row_index(row["keyframe_row"], "keyframe_row", frames)
    old = _row_index(row["matched_row"], "matched_row", frames)
    if new == old:
        raise InvalidRow("matched_row", "is keyframe_row: a closure joins two keyframes")
    pose = check_pose(_matrix(row["relative_pose"], "relative_pose", 4), "relative_pose")
    info = _matrix(row["information"], "information", 6)
    scale = max(float(np.abs(info).max()), 1.0)
    if not np.allclose(info, info.T, rtol=0.0, atol=INFORMATION_TOLERANCE * scale):
        raise InvalidRow("information", "must be symmetric")
    if float(np.linalg.eigvalsh((info + info.T) / 2).min()) < -INFORMATION_TOLERANCE * scale:
        raise InvalidRow("information", "must be positive semi-definite")
    yaw = _number(row["yaw_deg"], "yaw_deg", -180.0, 180.0)
    own = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
    if abs((yaw - own + 180.0) % 360.0 - 180.0) > YAW_TOLERANCE_DEG:
        raise InvalidRow("yaw_deg", f"{yaw:g} is not relative_pose's rotation about z ({own:g})")
    rmse = row["fitness_rmse_m"]
    return NewClosure(keyframe_id=new, matched_id=old, relative_pose=pose, information=info, yaw_deg=yaw,
                      verified_overlap=_number(row["verified_overlap"], "verified_overlap", 0.0, 1.0),
                      fitness_rmse_m=None if rmse is None else _number(rmse, "fitness_rmse_m", 0.0),
                      similarity=_number(row["similarity"], "similarity", 0.0, 1.0))
