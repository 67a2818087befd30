"""HTTP request -> (metadata model, scans) -> range images, with limits and stable error codes.

Three ways to send a scan:

* ``multipart/form-data``: file part(s) ``scan`` plus an optional text part ``meta`` holding the JSON
  request model. Batch inserts send several ``scan`` parts, in the order of ``meta.keyframes``.
* ``application/json``: the request model itself, the scan as a tiny ``points`` list.
* any other content type: the raw body is the scan (``?format=`` or the content type names the format,
  detected from magic bytes otherwise) and the request model comes URL-encoded in ``?meta=``.
  ``application/x-ros2-pointcloud2`` is a ``sensor_msgs/msg/PointCloud2`` as ROS 2 CDR bytes, so that a ROS
  node can forward the message it received unchanged (model/ros2_cdr.py).

Everything here raises ApiError or FormatError before anything is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from fastapi import Request
from pydantic import BaseModel, ValidationError
from starlette.datastructures import UploadFile

from model.formats import FORMATS, ROS2_POINTCLOUD2, FormatError, Scan, read_scan
from model.range_image import LidarSpec, range_image
from service.config import Settings
from service.errors import ApiError
from service.validation import CONTEXT_KEY, InvalidRow, check_range_image

M = TypeVar("M", bound=BaseModel)

ROS2_POINTCLOUD2_MEDIA_TYPE = "application/x-ros2-pointcloud2"
CONTENT_TYPE_FORMATS = {"application/x-npy": "npy", "application/x-pcd": "pcd", "application/x-ply": "ply",
                        "application/x-kitti-bin": "kitti_bin", ROS2_POINTCLOUD2_MEDIA_TYPE: ROS2_POINTCLOUD2}
MULTIPART_MAX_FIELDS = 8
POINT_WIDTHS = (3, 4)


@dataclass(frozen=True)
class RawScan:
    data: bytes | None = None
    filename: str | None = None
    points: list[list[float]] | None = None
    fmt: str | None = None


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refusing more than ``limit`` bytes (413 ``body_too_large``) without reading it all."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError as exc:
            raise ApiError(400, "bad_content_length", f"Content-Length {declared!r} is not a number") from exc
        if size > limit:
            raise ApiError(413, "body_too_large", f"the body has {size} bytes, the limit is {limit}")
    chunks = []
    total = 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > limit:
            raise ApiError(413, "body_too_large", f"the body exceeds the limit of {limit} bytes")
        chunks.append(chunk)
    body = b"".join(chunks)
    request._body = body  # Starlette's documented cache: request.form() reuses it instead of the stream
    return body


def _media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def _validate(schema: type[M], raw: bytes | str, settings: Settings) -> M:
    try:
        return schema.model_validate_json(raw or b"{}", context={CONTEXT_KEY: settings.row_limits()})
    except ValidationError:
        raise
    except ValueError as exc:  # pragma: no cover - pydantic reports JSON errors as ValidationError
        raise ApiError(422, "validation_error", str(exc)) from exc


async def parse_request(request: Request, schema: type[M], settings: Settings,
                        batch_field: str | None = None) -> tuple[M, list[RawScan]]:
    """Split a request into its metadata model and its scans.

    Args:
        batch_field: for batch requests, the list field of ``schema`` whose entries pair with the scans.
    """
    body = await read_body(request, settings.max_body_bytes)
    media = _media_type(request)
    if media == "application/json":
        meta = _validate(schema, body, settings)
        entries = getattr(meta, batch_field) if batch_field else [meta]
        scans = [RawScan(points=e.points, fmt=e.format) for e in entries]
        missing = [i for i, s in enumerate(scans) if s.points is None]
        if missing:
            raise ApiError(400, "missing_scan", "a JSON request carries its scan in 'points' (missing in "
                                                f"entry {missing[0]}); send binary scans as multipart")
        return meta, scans
    if media == "multipart/form-data":
        max_files = settings.max_batch_scans if batch_field else 1
        try:
            form = await request.form(max_files=max_files + 1, max_fields=MULTIPART_MAX_FIELDS)
        except Exception as exc:  # noqa: BLE001 - Starlette raises assorted parser errors for bad multipart
            raise ApiError(400, "bad_multipart", f"cannot parse the multipart body: {exc}") from exc
        meta_part = form.get("meta")
        if isinstance(meta_part, UploadFile):
            meta_raw: bytes | str = await meta_part.read()
        else:
            meta_raw = meta_part or "{}"
        meta = _validate(schema, meta_raw, settings)
        files = [f for f in form.getlist("scan") if isinstance(f, UploadFile)]
        if not files:
            raise ApiError(400, "missing_scan", "the multipart body has no 'scan' file part")
        entries = getattr(meta, batch_field) if batch_field else [meta]
        if len(files) != len(entries):
            raise ApiError(400, "scan_count_mismatch",
                           f"{len(files)} scan parts for {len(entries)} metadata entries")
        scans = [RawScan(data=await f.read(), filename=f.filename, fmt=e.format)
                 for f, e in zip(files, entries, strict=True)]
        return meta, scans
    if batch_field:
        raise ApiError(415, "unsupported_media_type", "batch requests are multipart/form-data or JSON")
    meta = _validate(schema, request.query_params.get("meta", "{}"), settings)
    fmt = (request.query_params.get("format") or getattr(meta, "format", None)
           or CONTENT_TYPE_FORMATS.get(media))
    return meta, [RawScan(data=body, fmt=fmt)]


def decode_scan(raw: RawScan, settings: Settings) -> Scan:
    """Bytes or a JSON point list -> Scan (points or range image)."""
    if raw.fmt is not None and raw.fmt not in FORMATS:
        raise ApiError(400, "unknown_format", f"unknown scan format {raw.fmt!r}; known: {', '.join(FORMATS)}")
    if raw.points is not None:
        if len(raw.points) > settings.max_json_points:
            raise ApiError(413, "too_many_points", f"{len(raw.points)} JSON points, the limit is "
                                                   f"{settings.max_json_points}; send a binary scan")
        if any(len(p) not in POINT_WIDTHS for p in raw.points):
            raise ApiError(400, "bad_points", "each JSON point is [x, y, z] or [x, y, z, intensity]")
        pts = np.zeros((len(raw.points), 4), dtype=np.float32)
        for i, p in enumerate(raw.points):
            pts[i, :len(p)] = p
        return Scan(points=pts)
    if not raw.data:
        raise ApiError(400, "empty_body", "the scan is empty")
    return read_scan(raw.data, raw.fmt, raw.filename, settings.max_points)


def to_range_image(scan: Scan, spec: LidarSpec) -> np.ndarray:
    """Project points with the map's sensor geometry; check a given range image against it."""
    if scan.range_image is not None:
        if scan.range_image.shape != spec.shape:
            raise ApiError(422, "range_image_shape", f"range image is {scan.range_image.shape[0]}x"
                                                     f"{scan.range_image.shape[1]}, the map's sensor "
                                                     f"makes {spec.beams}x{spec.width}")
        img = scan.range_image
        try:
            check_range_image(img, spec.shape, spec.max_range)
        except InvalidRow as exc:
            raise ApiError(422, "range_out_of_bounds", str(exc)) from exc
    else:
        if scan.points is None:  # pragma: no cover - Scan always holds one of the two
            raise FormatError("bad_scan", "no points and no range image")
        img = range_image(scan.points, spec)
    if not (img > 0).any():
        raise ApiError(422, "empty_scan", "no point of the scan falls inside the sensor's field of view "
                                          "and range; check the format and the map's geometry")
    return img
