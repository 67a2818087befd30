import io
import struct

import numpy as np
import pytest

from model.formats import (
    FormatError,
    detect_format,
    read_kitti_bin,
    read_npy,
    read_pcd,
    read_ply,
    read_scan,
    write_npy,
    write_pcd,
    write_ply,
)

PTS = np.array([[1.5, -2.25, 0.125, 0.5], [10.0, 20.0, -3.0, 0.0], [-7.0, 0.5, 1.0, 1.0]], dtype=np.float32)


def _codes(fn, data, **kw):
    with pytest.raises(FormatError) as info:
        fn(data, **kw)
    return info.value.code


def test_kitti_roundtrip_and_size_check():
    np.testing.assert_array_equal(read_kitti_bin(PTS.tobytes()), PTS)
    assert _codes(read_kitti_bin, PTS.tobytes()[:-3]) == "bad_kitti_bin"
    assert _codes(read_kitti_bin, PTS.tobytes(), max_points=2) == "too_many_points"


def test_kitti_from_path(tmp_path):
    p = tmp_path / "000000.bin"
    p.write_bytes(PTS.tobytes())
    np.testing.assert_array_equal(read_kitti_bin(p), PTS)
    np.testing.assert_array_equal(read_kitti_bin(str(p)), PTS)


@pytest.mark.parametrize("binary", [True, False])
def test_pcd_roundtrip(binary):
    np.testing.assert_allclose(read_pcd(write_pcd(PTS, binary=binary)), PTS, rtol=1e-6)


def test_pcd_binary_with_other_fields_and_types():
    # x y z as float64, an int16 ring field before intensity as uint8, and a 3-count normal field.
    head = (b"VERSION 0.7\nFIELDS x y z ring normal intensity\nSIZE 8 8 8 2 4 1\nTYPE F F F I F U\n"
            b"COUNT 1 1 1 1 3 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n")
    rec = struct.Struct("<dddh3fB")
    body = rec.pack(1.0, 2.0, 3.0, 7, 0, 0, 1, 200) + rec.pack(-1.0, -2.0, -3.0, 8, 1, 0, 0, 5)
    out = read_pcd(head + body)
    np.testing.assert_array_equal(out, [[1, 2, 3, 200], [-1, -2, -3, 5]])


def test_pcd_ascii_without_intensity_fills_zero():
    data = (b"# .PCD v0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n"
            b"1 2 3\n4 5 6\n")
    np.testing.assert_array_equal(read_pcd(data), [[1, 2, 3, 0], [4, 5, 6, 0]])


@pytest.mark.parametrize(("data", "code"), [
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\n", "bad_pcd"),  # no DATA line
    (b"FIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n", "bad_pcd"),  # no z
    (b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "bad_pcd"),  # SIZE count
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n", "bad_pcd"),  # short body
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 x\n", "bad_pcd"),  # not a number
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2\n", "bad_pcd"),  # short row
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA binary\n" + b"\0" * 12, "bad_pcd"),
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nHEIGHT 1\nPOINTS 2\nDATA ascii\n", "bad_pcd"),
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA binary_compressed\n", "unsupported_pcd_data"),
    (b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "bad_pcd"),  # F with size 3
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS -1\nDATA ascii\n", "bad_pcd"),
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii", "bad_pcd"),  # header never ends
    (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 2 1 1\nPOINTS 1\nDATA ascii\n1 1 2 3\n", "bad_pcd"),
    (b"\xff\xfeFIELDS\n", "bad_pcd"),
])
def test_pcd_malformed(data, code):
    assert _codes(read_pcd, data) == code


def test_pcd_point_limit_checked_before_parsing():
    data = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1000000000\nDATA binary\n"
    assert _codes(read_pcd, data, max_points=10) == "too_many_points"


@pytest.mark.parametrize("binary", [True, False])
def test_ply_roundtrip(binary):
    np.testing.assert_allclose(read_ply(write_ply(PTS, binary=binary)), PTS, rtol=1e-6)


def test_ply_binary_skips_a_preceding_element_and_reads_doubles():
    head = (b"ply\nformat binary_little_endian 1.0\ncomment made by hand\n"
            b"element camera 1\nproperty float f\n"
            b"element vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\n"
            b"element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    body = struct.pack("<f", 9.0) + struct.pack("<dddB", 1, 2, 3, 4) + struct.pack("<dddB", 5, 6, 7, 8)
    np.testing.assert_array_equal(read_ply(head + body), [[1, 2, 3, 0], [5, 6, 7, 0]])


def test_ply_ascii_skips_preceding_rows():
    data = (b"ply\nformat ascii 1.0\nelement camera 1\nproperty float f\nelement vertex 1\nproperty float x\n"
            b"property float y\nproperty float z\nproperty float intensity\nend_header\n9\n1 2 3 0.5\n")
    np.testing.assert_array_equal(read_ply(data), [[1, 2, 3, 0.5]])


@pytest.mark.parametrize(("data", "code"), [
    (b"plx\n", "bad_ply"),
    (b"ply\nformat binary_big_endian 1.0\nelement vertex 0\nproperty float x\nend_header\n",
     "unsupported_ply_format"),
    (b"ply\nformat ascii 1.0\nelement face 1\nproperty float x\nend_header\n1\n", "bad_ply"),  # no vertex
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
     "bad_ply"),  # no z
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float128 x\nend_header\n", "bad_ply"),
    (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "bad_ply"),  # property before element
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
     b"bogus line\nend_header\n1 2 3\n", "bad_ply"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n" + b"\0" * 12, "bad_ply"),  # truncated body
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
     b"property list uchar int idx\nend_header\n", "bad_ply"),
])
def test_ply_malformed(data, code):
    assert _codes(read_ply, data) == code


@pytest.mark.parametrize("cols", [3, 4])
def test_npy_points(cols):
    out = read_npy(write_npy(PTS[:, :cols].astype(np.float64)))
    assert out.range_image is None
    expected = PTS.copy()
    if cols == 3:
        expected[:, 3] = 0
    np.testing.assert_array_equal(out.points, expected)


def test_npy_range_image_normalises_empty_pixels():
    # Any 2-D array whose second axis is not 3 or 4 is a range image (a width of 3 or 4 means points).
    img = np.array([[1.0, 0.0, -5.0, 2.0, 7.0], [3.0, 4.0, 5.0, 6.0, 8.0]])
    out = read_npy(write_npy(img))
    assert out.points is None
    np.testing.assert_array_equal(out.range_image, [[1, -1, -1, 2, 7], [3, 4, 5, 6, 8]])


@pytest.mark.parametrize(("array", "code"), [
    (np.zeros((2, 3, 4)), "bad_npy"),
    (np.zeros(5), "bad_npy"),
    (np.array([["a", "b", "c"]]), "bad_npy"),
    (np.array([[1.0, np.nan], [1.0, 2.0]]), "bad_range_image"),
])
def test_npy_malformed(array, code):
    assert _codes(read_npy, write_npy(array)) == code


def test_npy_refuses_pickles_and_garbage():
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    assert _codes(read_npy, buf.getvalue()) == "bad_npy"
    assert _codes(read_npy, b"\x93NUMPY\x01\x00garbage") == "bad_npy"
    assert _codes(read_npy, b"not numpy") == "bad_npy"


def test_detection_and_dispatch():
    assert detect_format(write_pcd(PTS)) == "pcd"
    assert detect_format(write_ply(PTS)) == "ply"
    assert detect_format(write_npy(PTS)) == "npy"
    assert detect_format(PTS.tobytes()) == "kitti_bin"
    assert detect_format(PTS.tobytes(), "scan.PCD") == "pcd"  # the extension wins
    for data in (write_pcd(PTS), write_ply(PTS, binary=False), write_npy(PTS), PTS.tobytes()):
        np.testing.assert_allclose(read_scan(data).points, PTS, rtol=1e-6)
    with pytest.raises(FormatError) as info:
        read_scan(PTS.tobytes(), fmt="las")
    assert info.value.code == "unknown_format"
