"""File formats against bytes built from their published definitions, not by flowdepth.

A round trip through flowdepth's own writer and reader passes whatever symmetric mistake the
two share (u and v swapped, no x64, no 2**15 offset, the wrong depth scale), so here every
file is assembled by hand in the test (PNG chunks with ``struct`` and ``zlib``, ``.flo`` and
PPM byte by byte), the readers must decode it to the values the definition gives, and the
writers' output is decoded by the independent decoder below and checked the same way.

- KITTI flow PNG (devkit ``io_flow.h``): 16-bit RGB, ``u = (R - 2**15) / 64``,
  ``v = (G - 2**15) / 64``, ``B > 0`` = valid.
- KITTI depth PNG (depth-completion devkit): 16-bit gray, ``depth = value / 256`` m, 0 = none.
- Middlebury ``.flo``: float32 202021.25 (the bytes ``PIEH``), int32 width, int32 height,
  then row-major float32 (u, v) pairs, all little-endian.
- PPM P6: ``P6``, width, height, maxval as ASCII separated by whitespace (``#`` comments
  allowed), one whitespace byte, then RGB samples (big-endian 16 bit when maxval > 255).
"""

from __future__ import annotations

import re
import struct
import zlib

import numpy as np

from flowdepth.data.flow_io import (
    read_flo,
    read_kitti_depth,
    read_kitti_flow,
    write_flo,
    write_kitti_depth,
    write_kitti_flow,
)
from flowdepth.data.images import read_image
from flowdepth.data.ppm import read_ppm, write_ppm

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

# --- an independent PNG encoder and decoder (16-bit samples, non-interlaced) ------------------


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload)
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def png_16bit(rows: list[list[int]], color_type: int) -> bytes:
    """A PNG of 16-bit samples; ``rows`` holds each row's samples (channels interleaved)."""
    channels = {0: 1, 2: 3}[color_type]
    width = len(rows[0]) // channels
    header = struct.pack(">IIBBBBB", width, len(rows), 16, color_type, 0, 0, 0)
    scanlines = b"".join(b"\x00" + struct.pack(f">{len(row)}H", *row) for row in rows)
    return (
        PNG_SIGNATURE
        + png_chunk(b"IHDR", header)
        + png_chunk(b"IDAT", zlib.compress(scanlines))
        + png_chunk(b"IEND", b"")
    )


def decode_png_16bit(data: bytes) -> tuple[dict, list[list[int]]]:
    """(IHDR fields, rows of 16-bit samples) of a 16-bit gray or RGB PNG; checks every CRC."""
    assert data[:8] == PNG_SIGNATURE
    pos, idat, header = 8, b"", None
    while True:
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        payload = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length : pos + 12 + length])
        assert crc == zlib.crc32(kind + payload), f"bad CRC in {kind!r}"
        pos += 12 + length
        if kind == b"IHDR":
            keys = ("width", "height", "depth", "color_type", "compression", "filter", "interlace")
            header = dict(zip(keys, struct.unpack(">IIBBBBB", payload), strict=True))
        elif kind == b"IDAT":
            idat += payload
        elif kind == b"IEND":
            break
    channels = {0: 1, 2: 3}[header["color_type"]]
    assert header["depth"] == 16 and header["interlace"] == 0
    stride, bpp = header["width"] * channels * 2, channels * 2
    raw = zlib.decompress(idat)
    previous, rows = [0] * stride, []
    for y in range(header["height"]):
        kind, line = raw[y * (stride + 1)], list(raw[y * (stride + 1) + 1 : (y + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - bpp] if i >= bpp else 0
            b, c = previous[i], previous[i - bpp] if i >= bpp else 0
            p = a + b - c
            paeth = min((abs(p - a), 0, a), (abs(p - b), 1, b), (abs(p - c), 2, c))[2]
            line[i] = (line[i] + [0, a, b, (a + b) // 2, paeth][kind]) % 256
        rows.append([line[i] << 8 | line[i + 1] for i in range(0, stride, 2)])
        previous = line
    return header, rows


# --- KITTI flow -------------------------------------------------------------------------------

# (R, G, B) samples of a 2x3 flow PNG and the flow they encode
FLOW_SAMPLES = [
    [(32768, 32768, 1), (32864, 32624, 1), (1, 65535, 1)],
    [(40000, 20000, 0), (32769, 39168, 1), (32736, 32960, 65535)],
]
FLOW_UV = [
    [(0.0, 0.0), (1.5, -2.25), (-511.984375, 511.984375)],
    [(0.0, 0.0), (0.015625, 100.0), (-0.5, 3.0)],  # (0, 0): invalid, decodes to 0
]
FLOW_VALID = [[True, True, True], [False, True, True]]  # B > 0, not B == 1


def test_reader_decodes_a_hand_built_kitti_flow_png(tmp_path):
    path = tmp_path / "flow.png"
    path.write_bytes(png_16bit([[s for rgb in row for s in rgb] for row in FLOW_SAMPLES], 2))
    flow, valid = read_kitti_flow(path)
    assert flow.shape == (2, 3, 2) and flow.dtype == np.float32
    np.testing.assert_array_equal(flow, np.array(FLOW_UV, np.float32))  # u in channel 0
    np.testing.assert_array_equal(valid, FLOW_VALID)


def test_writer_produces_the_kitti_flow_samples(tmp_path):
    path = tmp_path / "flow.png"
    write_kitti_flow(path, np.array(FLOW_UV), np.array(FLOW_VALID))
    header, rows = decode_png_16bit(path.read_bytes())
    assert (header["width"], header["height"], header["color_type"]) == (3, 2, 2)
    for y, x in np.ndindex(2, 3):
        r, g, b = rows[y][3 * x : 3 * x + 3]
        assert b == (1 if FLOW_VALID[y][x] else 0), (y, x, b)
        if FLOW_VALID[y][x]:
            assert (r, g) == FLOW_SAMPLES[y][x][:2], (y, x)


# --- KITTI depth ------------------------------------------------------------------------------

DEPTH_SAMPLES = [[0, 256, 1], [25664, 65535, 12345]]
DEPTH_METRES = [[0.0, 1.0, 1 / 256], [100.25, 255.99609375, 48.22265625]]  # 0: no measurement


def test_reader_decodes_a_hand_built_kitti_depth_png(tmp_path):
    path = tmp_path / "depth.png"
    path.write_bytes(png_16bit(DEPTH_SAMPLES, 0))
    depth = read_kitti_depth(path)
    assert depth.dtype == np.float32
    np.testing.assert_array_equal(depth, np.array(DEPTH_METRES, np.float32))


def test_writer_produces_the_kitti_depth_samples(tmp_path):
    path = tmp_path / "depth.png"
    metres = np.array(DEPTH_METRES)
    metres[0, 0] = np.nan  # no measurement, however it is marked, is written as 0
    write_kitti_depth(path, metres)
    header, rows = decode_png_16bit(path.read_bytes())
    assert (header["width"], header["height"], header["color_type"]) == (3, 2, 0)
    assert rows == DEPTH_SAMPLES


# --- Middlebury .flo --------------------------------------------------------------------------

FLO_UV = [[(0.5, -1.25), (3.0, 4.0), (-7.75, 0.0)], [(1e10, -1e10), (2.5, 0.125), (-0.0, 9.5)]]


def flo_bytes(uv) -> bytes:
    values = [component for row in uv for pair in row for component in pair]
    return (
        b"PIEH" + struct.pack("<ii", len(uv[0]), len(uv)) + struct.pack(f"<{len(values)}f", *values)
    )


def test_flo_magic_is_the_float_202021_25():
    assert struct.pack("<f", 202021.25) == b"PIEH"


def test_reader_decodes_a_hand_built_flo(tmp_path):
    path = tmp_path / "flow.flo"
    path.write_bytes(flo_bytes(FLO_UV))  # width 3, height 2
    flow = read_flo(path)
    assert flow.shape == (2, 3, 2) and flow.dtype == np.float32
    np.testing.assert_array_equal(flow, np.array(FLO_UV, np.float32))


def test_writer_produces_the_flo_bytes(tmp_path):
    path = tmp_path / "flow.flo"
    write_flo(path, np.array(FLO_UV, np.float32))
    assert path.read_bytes() == flo_bytes(FLO_UV)


# --- PPM (P6) ---------------------------------------------------------------------------------

RGB = [[(255, 0, 0), (0, 255, 0), (0, 0, 255)], [(1, 2, 3), (250, 128, 7), (0, 0, 0)]]


def ppm_samples(rgb, wide: bool) -> bytes:
    values = [v for row in rgb for pixel in row for v in pixel]
    return struct.pack(f">{len(values)}{'H' if wide else 'B'}", *values)


def parse_p6(data: bytes) -> tuple[int, int, int, bytes]:
    """(width, height, maxval, sample bytes) of a P6 file, comments and any whitespace allowed."""
    gap = rb"(?:\s+|#[^\n]*\n)+"  # whitespace and comments
    header = re.match(rb"P6" + gap + rb"(\d+)" + gap + rb"(\d+)" + gap + rb"(\d+)\s", data)
    assert header, data[:40]
    width, height, maxval = (int(group) for group in header.groups())
    return width, height, maxval, data[header.end() :]


def test_reader_decodes_hand_built_ppm_files(tmp_path):
    expected = np.array(RGB, np.uint8)
    plain = tmp_path / "plain.ppm"
    plain.write_bytes(b"P6\n3 2\n255\n" + ppm_samples(RGB, wide=False))
    commented = tmp_path / "commented.ppm"
    commented.write_bytes(
        b"P6 # made by hand\n3\t 2\n# maxval next\n255\n" + ppm_samples(RGB, False)
    )
    for path in (plain, commented):
        np.testing.assert_array_equal(read_ppm(path), expected)
        np.testing.assert_array_equal(read_image(path), expected)
    wide = tmp_path / "wide.ppm"
    # high and low bytes differ, so a byte-order mistake shows
    wide_rgb = [[tuple((v * 257) ^ 1 for v in pixel) for pixel in row] for row in RGB]
    wide.write_bytes(b"P6\n3 2\n65535\n" + ppm_samples(wide_rgb, wide=True))
    decoded = read_ppm(wide)
    assert decoded.dtype == np.uint16
    np.testing.assert_array_equal(decoded, np.array(wide_rgb, np.uint16))


def test_writer_produces_p6_bytes(tmp_path):
    path = tmp_path / "out.ppm"
    write_ppm(path, np.array(RGB, np.uint8))
    assert parse_p6(path.read_bytes()) == (3, 2, 255, ppm_samples(RGB, wide=False))
    wide_rgb = [
        [(v * 257, 65535 - v, v) for v in (0, 1, 255)],
        [(7, 8, 9), (256, 1, 2)] + [(0, 0, 0)],
    ]
    write_ppm(path, np.array(wide_rgb, np.uint16))
    assert parse_p6(path.read_bytes()) == (3, 2, 65535, ppm_samples(wide_rgb, wide=True))
