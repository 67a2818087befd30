"""The one validator of a keyframe row, used by every way a row enters the store.

The API (single and batch inserts, localize) runs it from ``KeyframeCreate``'s validator, with the
server's limits passed as pydantic validation context; snapshot import runs it on every archive row. So an
import can never write a row that the API would refuse. Every check raises :class:`InvalidRow`, naming the
field, before anything is written.

What a row must be: a finite rigid pose (a rotation and a translation), a finite timestamp, robot and
session ids and tags within the configured lengths and counts, JSON metadata of finite numbers within
the configured size; for rows that carry them (import), a finite unit-length descriptor of the map's
dimension and a range image of finite ranges within the sensor's maximum range.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

# How far from orthonormal a pose's rotation block may be (float32 poses written by SLAM systems drift).
ROTATION_TOLERANCE = 1e-3
# How far from 1 the L2 norm of a descriptor may be (the encoder L2-normalises in float32).
UNIT_NORM_TOLERANCE = 1e-3
# Slack above the sensor's max range for a stored range image: the store keeps ranges in 1 cm steps
# (service/codec.py), so a pixel at max_range may read back up to half a centimetre above it.
RANGE_SLACK_M = 0.01
# Where the limits travel in pydantic's validation context (``model_validate_json(..., context=...)``).
CONTEXT_KEY = "row_limits"


class InvalidRow(ValueError):
    """A keyframe row breaks a rule; ``field`` names the part, the message says why."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class RowLimits:
    """The configurable bounds of a row (service/config.py ``Settings.row_limits()``)."""

    max_tags: int = 32
    max_id_length: int = 128
    max_metadata_bytes: int = 16 * 1024


def limits_from_context(context: Any) -> RowLimits:
    """The limits a caller passed as validation context, or the defaults."""
    if isinstance(context, Mapping) and isinstance(context.get(CONTEXT_KEY), RowLimits):
        return context[CONTEXT_KEY]
    return RowLimits()


def check_pose(matrix: Any, field: str = "pose") -> np.ndarray:
    """A 4x4 finite rigid transform (rotation block orthonormal with det +1, last row 0 0 0 1)."""
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidRow(field, "must be numbers") from exc
    if m.size == 16:
        m = m.reshape(4, 4)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InvalidRow(field, "must be a 4x4 matrix of finite numbers")
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise InvalidRow(field, "the last row of the matrix must be [0, 0, 0, 1]")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=ROTATION_TOLERANCE) or np.linalg.det(r) < 0:
        raise InvalidRow(field, "the upper-left 3x3 block must be a rotation matrix")
    return m


def check_timestamp(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InvalidRow("timestamp", "must be a finite number")
    return float(value)


def storable_text_problem(value: str) -> str | None:
    """Why a string cannot be kept as text by every store, or None: PostgreSQL's text type has no NUL
    character, so a stored string must not contain U+0000 on any store (one contract for both)."""
    return "must not contain the NUL character (U+0000)" if "\x00" in value else None


def check_id(value: Any, field: str, limits: RowLimits) -> str:
    if not isinstance(value, str):
        raise InvalidRow(field, "must be a string")
    if len(value) > limits.max_id_length:
        raise InvalidRow(field, f"{len(value)} characters, the limit is {limits.max_id_length}")
    if (problem := storable_text_problem(value)) is not None:
        raise InvalidRow(field, problem)
    return value


def check_tags(tags: Any, limits: RowLimits) -> list[str]:
    if not isinstance(tags, list):
        raise InvalidRow("tags", "must be a list of strings")
    if len(tags) > limits.max_tags:
        raise InvalidRow("tags", f"{len(tags)} tags, the limit is {limits.max_tags}")
    return [check_id(t, f"tags.{i}", limits) for i, t in enumerate(tags)]


def check_metadata(metadata: Any, limits: RowLimits) -> dict[str, Any]:
    """A JSON object of finite numbers, at most ``max_metadata_bytes`` as compact UTF-8 JSON (the form the
    store keeps it in, give or take spacing)."""
    if not isinstance(metadata, dict):
        raise InvalidRow("metadata", "must be a JSON object")
    try:
        text = json.dumps(metadata, allow_nan=False, separators=(",", ":"), ensure_ascii=False)
    except ValueError as exc:  # NaN / Infinity: JSON cannot carry them back (responses would show null)
        raise InvalidRow("metadata", "must hold finite numbers only (no NaN or Infinity)") from exc
    except (TypeError, RecursionError) as exc:
        raise InvalidRow("metadata", f"is not JSON data: {exc}") from exc
    size = len(text.encode("utf-8", errors="surrogatepass"))
    if size > limits.max_metadata_bytes:
        raise InvalidRow("metadata", f"{size} bytes as JSON, the limit is {limits.max_metadata_bytes}")
    return metadata


def check_row(pose: Any, timestamp: Any, robot_id: Any, session_id: Any, tags: Any, metadata: Any,
              limits: RowLimits) -> None:
    """Every rule on a row's pose and metadata fields (raises InvalidRow)."""
    check_pose(pose)
    check_timestamp(timestamp)
    check_id(robot_id, "robot_id", limits)
    check_id(session_id, "session_id", limits)
    check_tags(tags, limits)
    check_metadata(metadata, limits)


def check_descriptor(descriptor: np.ndarray, dim: int | None) -> None:
    """A finite, L2-unit descriptor with ``dim`` values (any length when ``dim`` is None)."""
    d = np.asarray(descriptor, dtype=np.float64)
    if d.ndim != 1 or d.size == 0:
        raise InvalidRow("descriptor", "must be a non-empty vector")
    if dim is not None and d.size != dim:
        raise InvalidRow("descriptor", f"has {d.size} values, the map's model makes {dim}")
    if not np.isfinite(d).all():
        raise InvalidRow("descriptor", "must be finite")
    norm = float(np.linalg.norm(d))
    if abs(norm - 1.0) > UNIT_NORM_TOLERANCE:
        raise InvalidRow("descriptor", f"must have unit length (L2 norm {norm:.6g})")


def check_range_image(image: np.ndarray, shape: Sequence[int], max_range: float,
                      field: str = "range_image") -> None:
    """Shape ``shape``, finite pixels, no range past ``max_range`` (pixels <= 0 are empty)."""
    if tuple(image.shape) != tuple(shape):
        raise InvalidRow(field, f"is {image.shape[0]}x{image.shape[1]}, the map's sensor makes "
                                f"{shape[0]}x{shape[1]}")
    if not np.isfinite(image).all():
        raise InvalidRow(field, "holds NaN or infinite pixels (use -1 for empty)")
    far = float(image.max(initial=0.0))
    if far > max_range + RANGE_SLACK_M:
        raise InvalidRow(field, f"holds a range of {far:.6g} m, the sensor's max_range is {max_range:g} m")
