"""Point-cloud readers, one function per format. Point readers return (N, 4) float32 x, y, z, intensity.

The service (uploads) and the dataset readers (files on disk) use the same functions, so real KITTI data
and uploads go through one code path.

Supported: KITTI ``.bin`` (float32 x, y, z, reflectance), ``.npy`` (Nx3 / Nx4 points or an HxW range image),
PCD v0.7 (``DATA ascii`` and ``DATA binary``; ``binary_compressed`` is refused), PLY 1.0 (ascii and binary
little-endian), and a ROS 2 ``sensor_msgs/msg/PointCloud2`` message in CDR bytes (``ros2_pointcloud2``,
never detected: name it; model/ros2_cdr.py and model/pointcloud2.py). Every malformed input raises
:class:`FormatError` with a stable ``code``.
A missing intensity channel is filled with zeros.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.format_error import FormatError
from model.pointcloud2 import cloud_points
from model.ros2_cdr import parse_pointcloud2

ROS2_POINTCLOUD2 = "ros2_pointcloud2"
FORMATS: tuple[str, ...] = ("kitti_bin", "npy", "pcd", "ply", ROS2_POINTCLOUD2)
_EXTENSIONS = {".bin": "kitti_bin", ".npy": "npy", ".pcd": "pcd", ".ply": "ply"}
_NPY_MAGIC = b"\x93NUMPY"
_PLY_MAGIC = b"ply"
_PCD_FIRST_KEYWORDS = (b"#", b"VERSION", b"FIELDS")
# A header is text; anything past this many bytes without the end-of-header keyword is not a header.
MAX_HEADER_BYTES = 64 * 1024
_POINT_COLUMNS = 3
_KITTI_RECORD_FLOATS = 4
_INTENSITY_NAMES = ("intensity", "reflectance", "i", "remission", "scalar_intensity")


@dataclass(frozen=True)
class Scan:
    """A decoded upload: exactly one of ``points`` ((N, 4) float32) or ``range_image`` ((H, W) float32)."""

    points: np.ndarray | None = None
    range_image: np.ndarray | None = None


def _raw(data: bytes | Path | str) -> bytes:
    return Path(data).read_bytes() if isinstance(data, (str, Path)) else bytes(data)


def _check_count(n: int, max_points: int | None) -> None:
    if max_points is not None and n > max_points:
        raise FormatError("too_many_points", f"the scan has {n} points, the limit is {max_points}")


def _to_points(xyz: np.ndarray, intensity: np.ndarray | None) -> np.ndarray:
    out = np.zeros((len(xyz), 4), dtype=np.float32)
    out[:, :3] = xyz
    if intensity is not None:
        out[:, 3] = intensity
    return out


def read_kitti_bin(data: bytes | Path | str, max_points: int | None = None) -> np.ndarray:
    """KITTI Velodyne layout: little-endian float32 records of (x, y, z, reflectance)."""
    raw = _raw(data)
    record = 4 * _KITTI_RECORD_FLOATS
    if len(raw) % record != 0:
        raise FormatError("bad_kitti_bin",
                          f"KITTI .bin size {len(raw)} bytes is not a multiple of 16 (4 float32)")
    _check_count(len(raw) // record, max_points)
    return np.frombuffer(raw, dtype="<f4").reshape(-1, 4).astype(np.float32, copy=True)


def _check_npy_size(raw: bytes) -> None:
    """Compare the header's claimed shape with the bytes that follow it, before ``np.load`` allocates the
    claimed array (a 20-byte header can claim terabytes: numpy allocates first and reads after)."""
    from numpy.lib import format as npy_format

    buf = io.BytesIO(raw)
    try:
        version = npy_format.read_magic(buf)
        if version == (1, 0):
            shape, _, dtype = npy_format.read_array_header_1_0(buf)
        else:
            shape, _, dtype = npy_format.read_array_header_2_0(buf)
    except (ValueError, OSError, EOFError, SyntaxError, TypeError) as exc:
        raise FormatError("bad_npy", f"cannot read the .npy header: {exc}") from exc
    if dtype.hasobject:
        raise FormatError("bad_npy", "the .npy array holds Python objects; only numeric arrays are read")
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    have = len(raw) - buf.tell()
    if need > have:
        raise FormatError("bad_npy", f"the .npy header promises {need} data bytes, the file has {have}")


def read_npy(data: bytes | Path | str, max_points: int | None = None) -> Scan:
    """A ``.npy`` array: (N, 3) or (N, 4) points, or any other 2-D shape as an (H, W) range image in metres.

    Range images use ``<= 0`` for empty pixels (normalised to -1); NaN or inf pixels are refused.
    Pickled (object) arrays are never loaded.
    """
    raw = _raw(data)
    if not raw.startswith(_NPY_MAGIC):
        raise FormatError("bad_npy", "not a .npy file (missing the \\x93NUMPY magic)")
    _check_npy_size(raw)
    try:
        arr = np.load(io.BytesIO(raw), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise FormatError("bad_npy", f"cannot read the .npy array: {exc}") from exc
    if arr.dtype.kind not in "fiu" or arr.dtype.fields is not None:
        raise FormatError("bad_npy", f"the .npy array must be numeric (float or int), got dtype {arr.dtype}")
    if arr.ndim != 2 or (arr.size == 0 and arr.shape[1] not in (3, 4)):
        raise FormatError("bad_npy", f"the .npy array must be 2-D (Nx3, Nx4 or HxW), got shape {arr.shape}")
    if arr.shape[1] in (3, 4):
        _check_count(arr.shape[0], max_points)
        arr = arr.astype(np.float32)
        return Scan(points=_to_points(arr[:, :3], arr[:, 3] if arr.shape[1] == 4 else None))
    img = arr.astype(np.float32)
    if not np.isfinite(img).all():
        raise FormatError("bad_range_image", "the range image contains NaN or inf pixels (use -1 for empty)")
    img[img <= 0] = -1.0
    return Scan(range_image=img)


# ----------------------------------------------------------------------------------------------------- PCD
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _split_header(raw: bytes, end_keyword: bytes, code: str) -> tuple[list[str], bytes]:
    """Header lines up to and including the one that starts with ``end_keyword``, and the body after it."""
    pos = 0
    lines: list[str] = []
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0 or nl > MAX_HEADER_BYTES:
            raise FormatError(code, f"header without a {end_keyword.decode()} line in the first "
                                    f"{MAX_HEADER_BYTES} bytes")
        try:
            line = raw[pos:nl].decode("ascii").strip()
        except UnicodeDecodeError as exc:
            raise FormatError(code, "the header is not ASCII text") from exc
        pos = nl + 1
        lines.append(line)
        if line.split(" ")[0] == end_keyword.decode():
            return lines, raw[pos:]


def _header_int(value: str, name: str, code: str) -> int:
    try:
        n = int(value)
    except ValueError as exc:
        raise FormatError(code, f"{name} must be an integer, got {value!r}") from exc
    if n < 0:
        raise FormatError(code, f"{name} must be >= 0, got {n}")
    return n


def _pick_xyz_i(names: list[str], code: str) -> tuple[list[str], str | None]:
    missing = [c for c in ("x", "y", "z") if c not in names]
    if missing:
        raise FormatError(code, f"the cloud has no {', '.join(missing)} field (fields: {' '.join(names)})")
    intensity = next((n for n in _INTENSITY_NAMES if n in names), None)
    return ["x", "y", "z"], intensity


def _records_to_points(records: np.ndarray, intensity: str | None) -> np.ndarray:
    xyz = np.stack([records[c].astype(np.float32) for c in ("x", "y", "z")], axis=1)
    inten = records[intensity].astype(np.float32) if intensity else None
    return _to_points(xyz.reshape(-1, 3), None if inten is None else inten.reshape(-1))


def _ascii_table(body: bytes, n_rows: int, n_cols: int, code: str) -> np.ndarray:
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError as exc:
        raise FormatError(code, "the ascii body is not ASCII text") from exc
    rows = [r for r in text.splitlines() if r.strip()]
    if len(rows) < n_rows:
        raise FormatError(code, f"the header promises {n_rows} points, the body has {len(rows)} rows")
    tokens = [r.split() for r in rows[:n_rows]]
    bad = next((i for i, t in enumerate(tokens) if len(t) != n_cols), None)
    if bad is not None:
        raise FormatError(code, f"row {bad} has {len(tokens[bad])} values, expected {n_cols}")
    try:
        return np.array(tokens, dtype=np.float64).reshape(n_rows, n_cols)
    except ValueError as exc:
        raise FormatError(code, f"a value is not a number: {exc}") from exc


def read_pcd(data: bytes | Path | str, max_points: int | None = None) -> np.ndarray:
    """Point Cloud Library PCD v0.7, ``DATA ascii`` or ``DATA binary``."""
    code = "bad_pcd"
    lines, body = _split_header(_raw(data), b"DATA", code)
    header: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS", "DATA"):
        if key not in header:
            raise FormatError(code, f"the PCD header has no {key} line")
    names = header["FIELDS"]
    counts = [_header_int(c, "COUNT", code) for c in header.get("COUNT", ["1"] * len(names))]
    if not (len(header["SIZE"]) == len(header["TYPE"]) == len(counts) == len(names)):
        raise FormatError(code, "FIELDS, SIZE, TYPE and COUNT must list the same number of entries")
    n = _header_int(header["POINTS"][0] if header["POINTS"] else "", "POINTS", code)
    if "WIDTH" in header and "HEIGHT" in header:
        w = _header_int(header["WIDTH"][0], "WIDTH", code)
        h = _header_int(header["HEIGHT"][0], "HEIGHT", code)
        if w * h != n:
            raise FormatError(code, f"WIDTH*HEIGHT = {w * h} differs from POINTS = {n}")
    _, intensity = _pick_xyz_i(names, code)
    for c in ("x", "y", "z") + ((intensity,) if intensity else ()):
        if counts[names.index(c)] != 1:
            raise FormatError(code, f"field {c} must have COUNT 1")
    _check_count(n, max_points)
    fields = []
    for name, size, typ, count in zip(names, header["SIZE"], header["TYPE"], counts, strict=True):
        dt = _PCD_TYPES.get((typ.upper(), _header_int(size, "SIZE", code)))
        if dt is None:
            raise FormatError(code, f"field {name}: unsupported TYPE {typ} with SIZE {size}")
        fields.append((name, "<" + dt, (count,)) if count != 1 else (name, "<" + dt))
    if len(set(names)) != len(names):
        raise FormatError(code, "duplicate field names in FIELDS")
    try:
        dtype = np.dtype(fields)
    except (ValueError, TypeError, OverflowError) as exc:  # e.g. a COUNT too large for numpy
        raise FormatError(code, f"the PCD fields do not make a record type: {exc}") from exc
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    if mode == "binary":
        need = n * dtype.itemsize
        if len(body) < need:
            raise FormatError(code, f"binary body has {len(body)} bytes, {n} points need {need}")
        records = np.frombuffer(body[:need], dtype=dtype)
    elif mode == "ascii":
        table = _ascii_table(body, n, sum(counts), code)
        records = np.zeros(n, dtype=[(nm, "<f8") for nm in names])
        starts = np.cumsum([0, *counts[:-1]])
        for nm, start in zip(names, starts, strict=True):
            records[nm] = table[:, start]  # a multi-count field keeps its first value
    elif mode == "binary_compressed":
        raise FormatError("unsupported_pcd_data", "PCD DATA binary_compressed is not supported; "
                                                  "save as binary or ascii")
    else:
        raise FormatError(code, f"unknown PCD DATA mode {mode!r}")
    return _records_to_points(records, intensity)


# ----------------------------------------------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def read_ply(data: bytes | Path | str, max_points: int | None = None) -> np.ndarray:
    """Stanford PLY 1.0, ``format ascii`` or ``binary_little_endian``; points are the ``vertex`` element.

    Elements before ``vertex`` must have fixed-size rows (no list properties) in binary files.
    """
    code = "bad_ply"
    raw = _raw(data)
    if not raw.startswith(_PLY_MAGIC):
        raise FormatError(code, "not a PLY file (first line must be 'ply')")
    lines, body = _split_header(raw, b"end_header", code)
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]], bool]] = []  # name, count, props, has_list
    for line in lines[1:]:
        parts = line.split()
        if not parts or parts[0] in ("comment", "obj_info", "end_header"):
            continue
        if parts[0] == "format":
            if len(parts) < 2:
                raise FormatError(code, "empty format line")
            fmt = parts[1]
        elif parts[0] == "element":
            if len(parts) != 3:
                raise FormatError(code, f"bad element line {line!r}")
            elements.append((parts[1], _header_int(parts[2], "element count", code), [], False))
        elif parts[0] == "property":
            if not elements:
                raise FormatError(code, "property before any element")
            name, count, props, _ = elements[-1]
            if len(parts) >= 2 and parts[1] == "list":
                elements[-1] = (name, count, props, True)
                continue
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise FormatError(code, f"bad property line {line!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
        else:
            raise FormatError(code, f"unknown header line {line!r}")
    if fmt not in ("ascii", "binary_little_endian"):
        code_fmt = "unsupported_ply_format" if fmt == "binary_big_endian" else code
        raise FormatError(code_fmt, f"PLY format {fmt!r} is not supported (ascii or binary_little_endian)")
    index = next((i for i, e in enumerate(elements) if e[0] == "vertex"), None)
    if index is None:
        raise FormatError(code, "the PLY file has no vertex element")
    _, n, props, has_list = elements[index]
    if has_list:
        raise FormatError(code, "list properties in the vertex element are not supported")
    names = [p[0] for p in props]
    if len(set(names)) != len(names):
        raise FormatError(code, "duplicate property names in the vertex element")
    _, intensity = _pick_xyz_i(names, code)
    _check_count(n, max_points)
    if fmt == "binary_little_endian":
        offset = 0
        for ename, count, eprops, elist in elements[:index]:
            if elist:
                raise FormatError(code, "an element with list properties precedes vertex in a binary file")
            try:
                offset += count * np.dtype([(p, "<" + t) for p, t in eprops]).itemsize
            except ValueError as exc:  # duplicate property names
                raise FormatError(code, f"element {ename}: {exc}") from exc
        dtype = np.dtype([(p, "<" + t) for p, t in props])
        need = offset + n * dtype.itemsize
        if len(body) < need:
            raise FormatError(code, f"binary body has {len(body)} bytes, the header needs {need}")
        records = np.frombuffer(body[offset:need], dtype=dtype)
    else:
        skip = sum(e[1] for e in elements[:index])
        text_rows = body.split(b"\n", skip)[-1] if skip else body
        table = _ascii_table(text_rows, n, len(props), code)
        records = np.zeros(n, dtype=[(p, "<f8") for p, _ in props])
        for col, p in enumerate(names):
            records[p] = table[:, col]
    return _records_to_points(records, intensity)


# ------------------------------------------------------------------------------------------------ dispatch
def detect_format(raw: bytes, filename: str | None = None) -> str:
    """Guess the format from the file name's extension, then from magic bytes; KITTI .bin otherwise."""
    if filename:
        ext = Path(filename).suffix.lower()
        if ext in _EXTENSIONS:
            return _EXTENSIONS[ext]
    if raw.startswith(_NPY_MAGIC):
        return "npy"
    if raw.startswith(_PLY_MAGIC + b"\n") or raw.startswith(_PLY_MAGIC + b"\r\n"):
        return "ply"
    if raw.lstrip().startswith(_PCD_FIRST_KEYWORDS):
        return "pcd"
    return "kitti_bin"


def read_scan(data: bytes | Path | str, fmt: str | None = None, filename: str | None = None,
              max_points: int | None = None) -> Scan:
    """Decode any supported format; ``fmt`` (one of :data:`FORMATS`) overrides detection."""
    raw = _raw(data)
    if fmt is None:
        fmt = detect_format(raw, filename if filename is not None else
                            (str(data) if isinstance(data, (str, Path)) else None))
    if fmt not in FORMATS:
        raise FormatError("unknown_format", f"unknown scan format {fmt!r}; known: {', '.join(FORMATS)}")
    if fmt == "npy":
        return read_npy(raw, max_points)
    if fmt == ROS2_POINTCLOUD2:
        return Scan(points=cloud_points(parse_pointcloud2(raw), max_points))
    reader = {"kitti_bin": read_kitti_bin, "pcd": read_pcd, "ply": read_ply}[fmt]
    return Scan(points=reader(raw, max_points))


# ------------------------------------------------------------------------------------------------- writers
def write_pcd(points: np.ndarray, binary: bool = True) -> bytes:
    """Serialise (N, 4) points as PCD v0.7 with fields x y z intensity (used by clients and tests)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 4)
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(pts)}\n"
            f"DATA {'binary' if binary else 'ascii'}\n").encode()
    if binary:
        return head + pts.astype("<f4").tobytes()
    return head + "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in pts).encode()


def write_ply(points: np.ndarray, binary: bool = True) -> bytes:
    """Serialise (N, 4) points as PLY 1.0 with float x y z intensity."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 4)
    head = (f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\nelement vertex {len(pts)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty float intensity\n"
            "end_header\n").encode()
    if binary:
        return head + pts.astype("<f4").tobytes()
    return head + "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in pts).encode()


def write_npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return buf.getvalue()
