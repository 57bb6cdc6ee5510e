"""PNG / PPM codec: round trips, every filter type against a naive decoder, real files, bad files."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flowdepth.data import DataFileNotFoundError, DataFormatError
from flowdepth.data.images import read_image
from flowdepth.data.png import (
    PNG_SIGNATURE,
    decode_png,
    encode_png,
    read_png,
    read_ppm,
    write_png,
    write_ppm,
)


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return (
        struct.pack(">I", len(payload))
        + kind
        + payload
        + struct.pack(">I", zlib.crc32(kind + payload))
    )


def _naive_paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    if pa <= pb and pa <= pc:
        return a
    return b if pb <= pc else c


def _naive_predict(kind: int, a: int, b: int, c: int) -> int:
    return [0, a, b, (a + b) // 2, _naive_paeth(a, b, c)][kind]


def _encode_with_filters(
    array: np.ndarray, filter_types: list[int], depth: int, color_type: int
) -> bytes:
    """An independent, byte-by-byte PNG encoder that uses the given filter type per row."""
    rows = np.ascontiguousarray(array.astype(">u2") if depth == 16 else array)
    rows = rows.view(np.uint8).reshape(array.shape[0], -1)
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[color_type]
    bpp = channels * depth // 8
    raw = bytearray()
    for y in range(rows.shape[0]):
        kind = filter_types[y]
        raw.append(kind)
        for i in range(rows.shape[1]):
            a = int(rows[y, i - bpp]) if i >= bpp else 0
            b = int(rows[y - 1, i]) if y > 0 else 0
            c = int(rows[y - 1, i - bpp]) if (y > 0 and i >= bpp) else 0
            raw.append((int(rows[y, i]) - _naive_predict(kind, a, b, c)) % 256)
    header = struct.pack(">IIBBBBB", array.shape[1], array.shape[0], depth, color_type, 0, 0, 0)
    return (
        PNG_SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(bytes(raw)))
        + _chunk(b"IEND", b"")
    )


def _naive_unfilter(data: bytes, num_rows: int) -> np.ndarray:
    """Byte-by-byte reference decoder of the first ``num_rows`` rows of an 8-bit RGB PNG."""
    width, height, depth, color_type = struct.unpack(">IIBB", data[16:26])
    assert (depth, color_type) == (8, 2)
    pos, idat = 8, b""
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        if data[pos + 4 : pos + 8] == b"IDAT":
            idat += data[pos + 8 : pos + 8 + length]
        pos += 12 + length
    raw = zlib.decompress(idat)
    stride, bpp = 3 * width, 3
    out = np.zeros((num_rows, stride), np.int64)
    for y in range(num_rows):
        kind = raw[y * (stride + 1)]
        for i in range(stride):
            f = raw[y * (stride + 1) + 1 + i]
            a = out[y, i - bpp] if i >= bpp else 0
            b = out[y - 1, i] if y > 0 else 0
            c = out[y - 1, i - bpp] if (y > 0 and i >= bpp) else 0
            out[y, i] = (f + _naive_predict(kind, int(a), int(b), int(c))) % 256
    return out.reshape(num_rows, width, 3).astype(np.uint8)


_SHAPES = [(5, 7), (5, 7, 1), (4, 9, 2), (6, 3, 3), (3, 4, 4), (1, 1, 3), (1, 17)]


@pytest.mark.parametrize("shape", _SHAPES)
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_png_round_trip(tmp_path, shape, dtype):
    rng = np.random.default_rng(0)
    array = rng.integers(0, np.iinfo(dtype).max, size=shape, endpoint=True).astype(dtype)
    write_png(tmp_path / "a.png", array)
    decoded = read_png(tmp_path / "a.png")
    expected = array[..., 0] if array.ndim == 3 and array.shape[2] == 1 else array
    assert decoded.dtype == dtype
    np.testing.assert_array_equal(decoded, expected)


@settings(max_examples=30, deadline=None)
@given(
    height=st.integers(1, 6),
    width=st.integers(1, 6),
    color=st.sampled_from([(0, 1), (2, 3), (4, 2), (6, 4)]),
    depth=st.sampled_from([8, 16]),
    seed=st.integers(0, 2**16),
)
def test_every_filter_type_decodes_like_the_naive_reference(height, width, color, depth, seed):
    color_type, channels = color
    rng = np.random.default_rng(seed)
    dtype = np.uint16 if depth == 16 else np.uint8
    array = rng.integers(0, np.iinfo(dtype).max, size=(height, width, channels), endpoint=True)
    array = array.astype(dtype)
    filter_types = [int(t) for t in rng.integers(0, 5, size=height)]
    decoded = decode_png(_encode_with_filters(array, filter_types, depth, color_type))
    np.testing.assert_array_equal(decoded, array[..., 0] if channels == 1 else array)


def test_encoder_is_deterministic_and_has_no_extra_chunks():
    array = np.arange(3 * 5 * 3, dtype=np.uint8).reshape(3, 5, 3)
    first, second = encode_png(array), encode_png(array.copy())
    assert first == second
    assert b"tIME" not in first and b"tEXt" not in first


def test_palette_and_low_bit_depth_gray():
    palette = bytes([10, 20, 30, 200, 100, 50, 0, 0, 255])
    indices = np.array([[0, 1, 2, 1], [2, 2, 0, 1]], np.uint8)
    # 2-bit palette: 4 pixels per byte, big-endian bit order within the byte
    raw = b"".join(
        b"\x00" + bytes([int(row[0]) << 6 | int(row[1]) << 4 | int(row[2]) << 2 | int(row[3])])
        for row in indices
    )
    header = struct.pack(">IIBBBBB", 4, 2, 2, 3, 0, 0, 0)
    data = (
        PNG_SIGNATURE
        + _chunk(b"IHDR", header)
        + _chunk(b"PLTE", palette)
        + _chunk(b"tRNS", bytes([255, 128]))
        + _chunk(b"IDAT", zlib.compress(raw))
        + _chunk(b"IEND", b"")
    )
    rgba = decode_png(data)
    colours = np.frombuffer(palette, np.uint8).reshape(3, 3)
    np.testing.assert_array_equal(rgba[..., :3], colours[indices])
    np.testing.assert_array_equal(rgba[..., 3], np.array([255, 128, 255])[indices])

    bits = np.array([[1, 0, 1, 1, 0, 0, 0, 1, 1]], np.uint8)  # 1-bit gray, 9 px -> 2 bytes
    raw = b"\x00" + np.packbits(bits, axis=1).tobytes()
    data = (
        PNG_SIGNATURE
        + _chunk(b"IHDR", struct.pack(">IIBBBBB", 9, 1, 1, 0, 0, 0, 0))
        + _chunk(b"IDAT", zlib.compress(raw))
        + _chunk(b"IEND", b"")
    )
    np.testing.assert_array_equal(decode_png(data), bits)


def test_real_png_with_average_and_paeth_rows_matches_naive_decoder(shared_data):
    path = shared_data / "middlebury_rubberwhale" / "frame10.png"
    image = read_png(path)
    assert image.shape == (388, 584, 3) and image.dtype == np.uint8
    np.testing.assert_array_equal(image[:24], _naive_unfilter(path.read_bytes(), 24))


def test_real_kitti_pngs_decode(shared_data):
    frame = read_image(shared_data / "kitti_flow_pair" / "frame1.png")
    assert frame.shape == (375, 1242, 3) and frame.dtype == np.uint8
    assert 40 < frame.mean() < 200 and frame.std() > 20
    flow = read_png(shared_data / "kitti_flow_pair" / "flow_gt.png")
    assert flow.shape == (375, 1242, 3) and flow.dtype == np.uint16


def test_ppm_round_trip_and_real_file(tmp_path, shared_data):
    rng = np.random.default_rng(1)
    for array in (
        rng.integers(0, 256, (4, 5, 3)).astype(np.uint8),
        rng.integers(0, 256, (4, 5)).astype(np.uint8),
        rng.integers(0, 65536, (3, 2, 3)).astype(np.uint16),
    ):
        write_ppm(tmp_path / "a.ppm", array)
        np.testing.assert_array_equal(read_ppm(tmp_path / "a.ppm"), array)
    (tmp_path / "c.ppm").write_bytes(b"P6\n# comment\n2 1\n255\n" + bytes(range(6)))
    np.testing.assert_array_equal(read_ppm(tmp_path / "c.ppm"), np.arange(6).reshape(1, 2, 3))
    chairs = read_image(shared_data / "flyingchairs" / "0000000-img0.ppm")
    assert chairs.shape == (384, 512, 3) and chairs.std() > 10


def test_read_image_normalises_to_rgb8(tmp_path):
    gray16 = np.array([[0, 65535], [257, 32896]], np.uint16)
    write_png(tmp_path / "g.png", gray16)
    rgb = read_image(tmp_path / "g.png")
    assert rgb.shape == (2, 2, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[..., 0], [[0, 255], [1, 128]])
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., 1] = 7
    write_png(tmp_path / "a.png", rgba)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), rgba[..., :3])


# ----------------------------------------------------------------------------- bad files


def test_missing_file_names_the_file(tmp_path):
    with pytest.raises(DataFileNotFoundError, match="nothere.png"):
        read_png(tmp_path / "nothere.png")
    with pytest.raises(FileNotFoundError):
        read_image(tmp_path / "nothere.ppm")


@pytest.mark.parametrize("cut", [20, 40, -13, -1])
def test_truncated_png(tmp_path, cut):
    rng = np.random.default_rng(0)
    data = encode_png(rng.integers(0, 256, (32, 32, 3)).astype(np.uint8))
    path = tmp_path / "cut.png"
    path.write_bytes(data[:cut])
    with pytest.raises(DataFormatError, match=r"cut\.png.*(truncated|CRC)"):
        read_png(path)


def test_truncated_image_data_with_valid_chunks(tmp_path):
    raw = zlib.compress(b"\x00" + bytes(6))  # one row of a 2-row RGB image
    data = (
        PNG_SIGNATURE
        + _chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0))
        + _chunk(b"IDAT", raw)
        + _chunk(b"IEND", b"")
    )
    (tmp_path / "short.png").write_bytes(data)
    with pytest.raises(DataFormatError, match=r"short\.png: truncated PNG image data"):
        read_png(tmp_path / "short.png")


def test_corrupt_and_unsupported_pngs(tmp_path):
    data = bytearray(encode_png(np.zeros((4, 4), np.uint8)))
    data[40] ^= 0xFF
    (tmp_path / "crc.png").write_bytes(bytes(data))
    with pytest.raises(DataFormatError, match="CRC mismatch"):
        read_png(tmp_path / "crc.png")
    (tmp_path / "jpeg.png").write_bytes(b"\xff\xd8\xff\xe0" + bytes(20))
    with pytest.raises(DataFormatError, match=r"jpeg\.png: not a PNG"):
        read_png(tmp_path / "jpeg.png")
    interlaced = (
        PNG_SIGNATURE
        + _chunk(b"IHDR", struct.pack(">IIBBBBB", 2, 2, 8, 0, 0, 0, 1))
        + _chunk(b"IDAT", zlib.compress(bytes(8)))
        + _chunk(b"IEND", b"")
    )
    (tmp_path / "adam7.png").write_bytes(interlaced)
    with pytest.raises(DataFormatError, match="interlaced"):
        read_png(tmp_path / "adam7.png")


def test_truncated_ppm_and_bad_magic(tmp_path):
    (tmp_path / "t.ppm").write_bytes(b"P6\n4 4\n255\n" + bytes(10))
    with pytest.raises(DataFormatError, match=r"t\.ppm: truncated PPM"):
        read_ppm(tmp_path / "t.ppm")
    (tmp_path / "b.ppm").write_bytes(b"P3\n1 1\n255\n0 0 0\n")
    with pytest.raises(DataFormatError, match="not a binary PPM"):
        read_ppm(tmp_path / "b.ppm")
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(DataFormatError, match="unknown image extension"):
        read_image(tmp_path / "x.bmp")


def test_writer_rejects_bad_arrays(tmp_path):
    with pytest.raises(TypeError, match="uint8 or uint16"):
        write_png(tmp_path / "f.png", np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="C in 1..4"):
        write_png(tmp_path / "f.png", np.zeros((2, 2, 5), np.uint8))
