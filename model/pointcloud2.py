"""``sensor_msgs/PointCloud2`` to points: any field layout, byte order, padding and organisation.

A PointCloud2 is a ``height x width`` grid of records of ``point_step`` bytes, rows ``row_step`` bytes apart
(``row_step >= width * point_step``: drivers may pad rows). ``fields`` names where each channel sits in a
record (byte ``offset``, a ``datatype`` code of ``sensor_msgs/PointField``, a ``count``); ``is_bigendian``
gives the byte order of every field. Organised clouds (``height > 1``, e.g. an Ouster driver's 64 x 1024)
mark missing returns with NaN coordinates; those points, and any with an infinite coordinate, are dropped.
Intensity is the first of the usual channel names (``intensity``, ``reflectivity`` ...) present, zeros
otherwise; a non-finite intensity reads as 0.

This module knows the message's fields only, not how they were serialised: ``model/ros2_cdr.py`` parses
ROS 2 CDR bytes into :class:`PointCloud2`, ``service/ros/bags.py`` gets one from a bag via ``rosbags``.
Every malformed cloud raises :class:`model.format_error.FormatError` with code ``bad_pointcloud2``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.format_error import FormatError

CODE = "bad_pointcloud2"
# sensor_msgs/PointField datatype codes -> numpy kind and size (without byte order)
DATATYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
INTENSITY_NAMES = ("intensity", "reflectivity", "reflectance", "i", "remission", "signal")
XYZ = ("x", "y", "z")


@dataclass(frozen=True)
class PointField:
    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True)
class PointCloud2:
    """The fields of a ``sensor_msgs/PointCloud2`` that carry the points (``data`` as raw bytes), plus the
    header's stamp (seconds) and frame."""

    height: int
    width: int
    fields: tuple[PointField, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes = field(repr=False)
    is_dense: bool = False
    stamp: float = 0.0
    frame_id: str = ""


def _record_dtype(cloud: PointCloud2, names: list[str]) -> np.dtype:
    """A numpy record type of ``point_step`` bytes holding ``names`` at their offsets."""
    order = ">" if cloud.is_bigendian else "<"
    by_name = {f.name: f for f in cloud.fields}
    formats, offsets = [], []
    for name in names:
        f = by_name[name]
        kind = DATATYPES.get(f.datatype)
        if kind is None:
            raise FormatError(CODE, f"field {name!r} has datatype {f.datatype}; PointField datatypes are 1-8")
        if f.count != 1:
            raise FormatError(CODE, f"field {name!r} has count {f.count}; x, y, z and intensity need 1")
        size = int(kind[1])
        if f.offset < 0 or f.offset + size > cloud.point_step:
            raise FormatError(CODE, f"field {name!r} ({size} bytes at offset {f.offset}) does not fit in "
                                    f"point_step {cloud.point_step}")
        formats.append(order + kind)
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": cloud.point_step})


def check_layout(cloud: PointCloud2, max_points: int | None = None) -> None:
    """Refuse a cloud whose sizes do not add up, before anything is allocated."""
    for name in ("height", "width", "point_step", "row_step"):
        if getattr(cloud, name) < 0:
            raise FormatError(CODE, f"{name} is negative")
    n = cloud.height * cloud.width
    if max_points is not None and n > max_points:
        raise FormatError("too_many_points", f"the cloud has {cloud.height}x{cloud.width} = {n} points, the "
                                             f"limit is {max_points}")
    if n and cloud.point_step == 0:
        raise FormatError(CODE, "point_step is 0")
    if cloud.row_step < cloud.width * cloud.point_step:
        raise FormatError(CODE, f"row_step {cloud.row_step} is less than width x point_step = "
                                f"{cloud.width} x {cloud.point_step}")
    need = cloud.height * cloud.row_step
    if len(cloud.data) < need:
        raise FormatError(CODE, f"data has {len(cloud.data)} bytes, height x row_step = {cloud.height} x "
                                f"{cloud.row_step} needs {need}")
    names = [f.name for f in cloud.fields]
    if len(set(names)) != len(names):
        raise FormatError(CODE, f"duplicate field names: {' '.join(names)}")
    missing = [c for c in XYZ if c not in names]
    if missing:
        raise FormatError(CODE, f"the cloud has no {', '.join(missing)} field (fields: {' '.join(names)})")


def cloud_points(cloud: PointCloud2, max_points: int | None = None) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity of the cloud's finite points, row by row."""
    check_layout(cloud, max_points)
    names = [f.name for f in cloud.fields]
    intensity = next((n for n in INTENSITY_NAMES if n in names), None)
    wanted = [*XYZ, intensity] if intensity else list(XYZ)
    dtype = _record_dtype(cloud, wanted)
    if cloud.height * cloud.width == 0:
        return np.zeros((0, 4), np.float32)
    raw = np.frombuffer(cloud.data, dtype=np.uint8, count=cloud.height * cloud.row_step)
    rows = raw.reshape(cloud.height, cloud.row_step)[:, :cloud.width * cloud.point_step]
    records = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    out = np.zeros((len(records), 4), np.float32)
    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32 becomes inf: dropped below
        for col, name in enumerate(XYZ):
            out[:, col] = records[name]
        if intensity:
            out[:, 3] = records[intensity]
    out[~np.isfinite(out[:, 3]), 3] = 0.0
    return out[np.isfinite(out[:, :3]).all(axis=1)]


def make_cloud(points: np.ndarray, *, dtype: str = "f4", bigendian: bool = False, height: int = 1,
               intensity: str | None = "intensity", pad: int = 0, row_pad: int = 0,
               xyz_offset: int = 0) -> PointCloud2:
    """A PointCloud2 of (N, 3|4) ``points`` (N divisible by ``height``) with the given layout: x, y, z (and
    intensity) as ``dtype`` ("f4" or "f8"), ``pad`` unused bytes after each point, ``row_pad`` after each
    row, ``xyz_offset`` bytes before x. For clients and tests (the inverse of :func:`cloud_points`)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (3, 4) or len(pts) % height:
        raise ValueError(f"points must be (N, 3) or (N, 4) with N divisible by height, got {pts.shape}")
    size = np.dtype(dtype).itemsize
    code = {"f4": FLOAT32, "f8": FLOAT64}[dtype]
    names = [*XYZ, intensity] if intensity and pts.shape[1] == 4 else list(XYZ)
    fields = tuple(PointField(n, xyz_offset + i * size, code) for i, n in enumerate(names))
    step = xyz_offset + len(names) * size + pad
    width = len(pts) // height
    rec = np.dtype({"names": names, "formats": [(">" if bigendian else "<") + dtype] * len(names),
                    "offsets": [f.offset for f in fields], "itemsize": step})
    records = np.zeros(len(pts), rec)
    for i, n in enumerate(names):
        records[n] = pts[:, i]
    rows = records.view(np.uint8).reshape(height, width * step)
    data = np.concatenate([rows, np.zeros((height, row_pad), np.uint8)], axis=1).tobytes()
    return PointCloud2(height=height, width=width, fields=fields, is_bigendian=bigendian, point_step=step,
                       row_step=width * step + row_pad, data=data)
