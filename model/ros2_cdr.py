"""ROS 2 CDR bytes of a ``sensor_msgs/msg/PointCloud2`` <-> :class:`model.pointcloud2.PointCloud2`.

What a ROS 2 node receives from ``rclpy`` with ``raw=True`` (or a rosbag2 stores) is the message in CDR
(OMG XCDR1, plain): a 4-byte encapsulation header (``00 01`` little-endian or ``00 00`` big-endian, then
two option bytes) and the fields in declaration order, each primitive aligned to its own size counted from
the end of that header; a string is a uint32 length (with its NUL) and the bytes, a sequence a uint32 count
and the elements. The message::

    std_msgs/Header header    (int32 sec, uint32 nanosec, string frame_id)
    uint32 height, uint32 width
    sensor_msgs/PointField[] fields    (string name, uint32 offset, uint8 datatype, uint32 count)
    bool is_bigendian, uint32 point_step, uint32 row_step
    uint8[] data
    bool is_dense

Parsed by hand (about 80 lines, no ROS install and no ``rosbags`` in the server) so that every truncation or
impossible length is refused with a :class:`FormatError` naming the field, before any allocation.
"""

from __future__ import annotations

import struct

from model.format_error import FormatError
from model.pointcloud2 import PointCloud2, PointField

CODE = "bad_pointcloud2"
ENCAPSULATION_BYTES = 4
CDR_BE, CDR_LE = b"\x00\x00", b"\x00\x01"
MAX_FIELDS = 64  # a PointCloud2 has a handful of channels; more is not a point cloud
MAX_NAME_BYTES = 256
NANOSECONDS = 1e-9
NANOS_PER_SECOND = 1_000_000_000


class _Reader:
    def __init__(self, raw: bytes, order: str) -> None:
        self.raw = raw
        self.pos = ENCAPSULATION_BYTES
        self.order = order

    def _take(self, size: int, what: str) -> bytes:
        if self.pos + size > len(self.raw):
            raise FormatError(CODE, f"the message ends inside {what} (byte {self.pos}, needs {size} more, "
                                    f"has {len(self.raw) - self.pos})")
        out = self.raw[self.pos:self.pos + size]
        self.pos += size
        return out

    def _align(self, size: int) -> None:
        self.pos += (-(self.pos - ENCAPSULATION_BYTES)) % size

    def prim(self, fmt: str, what: str) -> int:
        size = struct.calcsize(fmt)
        self._align(size)
        return struct.unpack(self.order + fmt, self._take(size, what))[0]

    def string(self, what: str, limit: int) -> str:
        n = self.prim("I", f"the length of {what}")
        if n == 0 or n > limit:
            raise FormatError(CODE, f"{what} has length {n}; expected 1 to {limit} bytes with its NUL")
        data = self._take(n, what)
        if data[-1:] != b"\0":
            raise FormatError(CODE, f"{what} is not NUL-terminated")
        try:
            return data[:-1].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FormatError(CODE, f"{what} is not UTF-8 text") from exc

    def octets(self, what: str) -> bytes:
        n = self.prim("I", f"the length of {what}")
        return self._take(n, what)


def parse_pointcloud2(raw: bytes) -> PointCloud2:
    """Decode one CDR-serialised ``sensor_msgs/msg/PointCloud2``."""
    raw = bytes(raw)
    if len(raw) < ENCAPSULATION_BYTES:
        raise FormatError(CODE, f"{len(raw)} bytes: too short for a CDR message (4-byte encapsulation "
                                "header)")
    kind = raw[:2]
    if kind not in (CDR_BE, CDR_LE):
        raise FormatError(CODE, f"encapsulation {kind.hex()} is not plain CDR (0000 big-endian or 0001 "
                                "little-endian); is this a ROS 2 serialised PointCloud2?")
    r = _Reader(raw, "<" if kind == CDR_LE else ">")
    sec = r.prim("i", "header.stamp.sec")
    nanosec = r.prim("I", "header.stamp.nanosec")
    frame_id = r.string("header.frame_id", MAX_NAME_BYTES)
    height = r.prim("I", "height")
    width = r.prim("I", "width")
    n_fields = r.prim("I", "the length of fields")
    if n_fields > MAX_FIELDS:
        raise FormatError(CODE, f"{n_fields} point fields; at most {MAX_FIELDS} are read")
    fields = []
    for i in range(n_fields):
        name = r.string(f"fields[{i}].name", MAX_NAME_BYTES)
        offset = r.prim("I", f"fields[{i}].offset")
        datatype = r.prim("B", f"fields[{i}].datatype")
        count = r.prim("I", f"fields[{i}].count")
        fields.append(PointField(name, offset, datatype, count))
    is_bigendian = bool(r.prim("B", "is_bigendian"))
    point_step = r.prim("I", "point_step")
    row_step = r.prim("I", "row_step")
    data = r.octets("data")
    is_dense = bool(r.prim("B", "is_dense"))
    return PointCloud2(height=height, width=width, fields=tuple(fields), is_bigendian=is_bigendian,
                       point_step=point_step, row_step=row_step, data=data, is_dense=is_dense,
                       stamp=sec + nanosec * NANOSECONDS, frame_id=frame_id)


class _Writer:
    def __init__(self, order: str) -> None:
        self.order = order
        self.buf = bytearray()

    def prim(self, fmt: str, value: int) -> None:
        size = struct.calcsize(fmt)
        self.buf += b"\0" * ((-len(self.buf)) % size)
        self.buf += struct.pack(self.order + fmt, value)

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\0"
        self.prim("I", len(data))
        self.buf += data

    def octets(self, data: bytes) -> None:
        self.prim("I", len(data))
        self.buf += data


def serialize_pointcloud2(cloud: PointCloud2, little_endian: bool = True) -> bytes:
    """CDR bytes of ``cloud`` as a ROS 2 publisher would send them (for clients and tests)."""
    w = _Writer("<" if little_endian else ">")
    sec = int(cloud.stamp // 1)
    w.prim("i", sec)
    w.prim("I", min(round((cloud.stamp - sec) / NANOSECONDS), NANOS_PER_SECOND - 1))
    w.string(cloud.frame_id)
    w.prim("I", cloud.height)
    w.prim("I", cloud.width)
    w.prim("I", len(cloud.fields))
    for f in cloud.fields:
        w.string(f.name)
        w.prim("I", f.offset)
        w.prim("B", f.datatype)
        w.prim("I", f.count)
    w.prim("B", int(cloud.is_bigendian))
    w.prim("I", cloud.point_step)
    w.prim("I", cloud.row_step)
    w.octets(cloud.data)
    w.prim("B", int(cloud.is_dense))
    return (CDR_LE if little_endian else CDR_BE) + b"\0\0" + bytes(w.buf)
