"""A small, dependency-free PNG and PPM/PGM codec that keeps 16-bit samples.

Pillow decodes 16-bit RGB PNGs (the KITTI flow ground truth) to 8 bits, so flowdepth reads
and writes PNGs itself: zlib plus the five PNG row filters.

PPM/PGM live in :mod:`flowdepth.data.ppm` (re-exported here); :func:`flowdepth.data.images.read_image`
reads frames of any format (JPEG and 8-bit PNG through Pillow, 16-bit PNG through this codec).

Supported: non-interlaced PNGs of colour types gray (1/2/4/8/16 bit), gray+alpha, RGB,
RGBA (8/16 bit) and palette (1/2/4/8 bit, with ``tRNS`` alpha). Chunk CRCs are checked.
Adam7-interlaced files raise :class:`DataFormatError`.

Arrays: ``(H, W)`` for one channel, ``(H, W, C)`` otherwise; uint8 for bit depths <= 8,
uint16 for 16. :func:`read_png` returns the stored sample values unscaled (a 1-bit gray
image gives 0/1); :func:`to_rgb8` normalises any decoded image to ``(H, W, 3)`` uint8.

The encoder is deterministic (fixed zlib level, no time or text chunks). It picks, per row,
the None/Sub/Up filter with the smallest sum of absolute residuals; Average and Paeth are
never written because their decoding is sequential along the row (our decoder handles them
with a slower wavefront), and our own files are read in training loops.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from .errors import DataFormatError, require_file
from .ppm import decode_ppm, encode_ppm, read_ppm, write_ppm

__all__ = [
    "decode_png",
    "decode_ppm",
    "encode_png",
    "encode_ppm",
    "read_png",
    "read_ppm",
    "to_rgb8",
    "write_png",
    "write_ppm",
]

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
COMPRESSION_LEVEL = 6

_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}
_BIT_DEPTHS = {0: (1, 2, 4, 8, 16), 2: (8, 16), 3: (1, 2, 4, 8), 4: (8, 16), 6: (8, 16)}
_COLOR_TYPE_OF_CHANNELS = {1: 0, 2: 4, 3: 2, 4: 6}


# ----------------------------------------------------------------------------- decoding


def _chunks(data: bytes, source: str | Path | None) -> list[tuple[bytes, bytes]]:
    """Split a PNG byte string into (type, payload) chunks, checking signature and CRCs."""
    if data[:8] != PNG_SIGNATURE:
        raise DataFormatError(source, "not a PNG file (bad signature)")
    chunks = []
    pos = 8
    while True:
        if pos + 8 > len(data):
            raise DataFormatError(source, "truncated PNG: file ends before the IEND chunk")
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        end = pos + 8 + length + 4
        if end > len(data):
            raise DataFormatError(
                source, f"truncated PNG: chunk {kind!r} needs {length} bytes, file ends early"
            )
        payload = data[pos + 8 : pos + 8 + length]
        (crc,) = struct.unpack(">I", data[end - 4 : end])
        if zlib.crc32(kind + payload) != crc:
            raise DataFormatError(source, f"corrupt PNG: CRC mismatch in chunk {kind!r}")
        chunks.append((kind, payload))
        pos = end
        if kind == b"IEND":
            return chunks


def _paeth(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _unfilter_rows(filtered: np.ndarray, types: np.ndarray, bpp: int) -> np.ndarray:
    """Undo None/Sub/Up filters row by row (each row is vectorised)."""
    out = np.empty_like(filtered)
    prev = np.zeros(filtered.shape[1], np.uint8)
    for y, kind in enumerate(types):
        row = filtered[y]
        if kind == 1:
            row = np.cumsum(row.reshape(-1, bpp), axis=0, dtype=np.uint8).reshape(-1)
        elif kind == 2:
            row = row + prev
        out[y] = row
        prev = out[y]
    return out


def _unfilter_wavefront(filtered: np.ndarray, types: np.ndarray, bpp: int) -> np.ndarray:
    """Undo any mix of the five filters.

    Pixel (y, x) depends on (y, x-1), (y-1, x) and (y-1, x-1), so all pixels on one
    anti-diagonal y + x = s can be reconstructed together: H + W vectorised steps.
    """
    height, rowbytes = filtered.shape
    units = rowbytes // bpp
    residual = filtered.reshape(height, units, bpp).astype(np.int16)
    recon = np.zeros((height + 1, units + 1, bpp), np.int16)  # one zero row/column of padding
    row_types = types.astype(np.intp)
    zero = np.zeros((1, bpp), np.int16)
    for step in range(height + units - 1):
        ys = np.arange(max(0, step - units + 1), min(height - 1, step) + 1)
        xs = step - ys
        left, up, upleft = recon[ys + 1, xs], recon[ys, xs + 1], recon[ys, xs]
        choices = [zero, left, up, (left + up) >> 1, _paeth(left, up, upleft)]
        predicted = np.choose(row_types[ys][:, None], choices)
        recon[ys + 1, xs + 1] = (residual[ys, xs] + predicted) & 0xFF
    return recon[1:, 1:].reshape(height, rowbytes).astype(np.uint8)


def _decode(data: bytes, source: str | Path | None) -> tuple[np.ndarray, int]:
    """PNG bytes -> (samples array, bit depth)."""
    chunks = _chunks(data, source)
    if not chunks or chunks[0][0] != b"IHDR" or len(chunks[0][1]) != 13:
        raise DataFormatError(source, "corrupt PNG: first chunk is not a valid IHDR")
    width, height, depth, color_type, compression, filter_method, interlace = struct.unpack(
        ">IIBBBBB", chunks[0][1]
    )
    if color_type not in _CHANNELS or depth not in _BIT_DEPTHS[color_type]:
        raise DataFormatError(
            source, f"unsupported PNG colour type {color_type} with bit depth {depth}"
        )
    if compression != 0 or filter_method != 0:
        raise DataFormatError(source, "unknown PNG compression or filter method")
    if interlace != 0:
        raise DataFormatError(source, "Adam7-interlaced PNGs are not supported")
    if width == 0 or height == 0:
        raise DataFormatError(source, f"PNG has zero size {width}x{height}")

    compressed = b"".join(payload for kind, payload in chunks if kind == b"IDAT")
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(compressed)
    except zlib.error as exc:
        raise DataFormatError(source, f"corrupt PNG image data ({exc})") from exc
    channels = _CHANNELS[color_type]
    bits_per_pixel = channels * depth
    rowbytes = (width * bits_per_pixel + 7) // 8
    if not inflater.eof or len(raw) < height * (rowbytes + 1):
        raise DataFormatError(
            source,
            f"truncated PNG image data: {len(raw)} of {height * (rowbytes + 1)} bytes "
            f"for {width}x{height}",
        )
    rows = np.frombuffer(raw, np.uint8, count=height * (rowbytes + 1)).reshape(height, -1)
    types, filtered = rows[:, 0], rows[:, 1:]
    if types.max() > 4:
        raise DataFormatError(source, f"corrupt PNG: unknown row filter type {types.max()}")
    bpp = max(1, bits_per_pixel // 8)
    if types.max() <= 2:
        unfiltered = _unfilter_rows(filtered, types, bpp)
    else:
        unfiltered = _unfilter_wavefront(filtered, types, bpp)

    if depth == 16:
        samples = unfiltered.view(">u2").astype(np.uint16)
    elif depth == 8:
        samples = unfiltered
    else:
        bits = np.unpackbits(unfiltered, axis=1).reshape(height, -1, depth)
        weights = (1 << np.arange(depth - 1, -1, -1)).astype(np.uint8)
        samples = (bits * weights).sum(axis=2, dtype=np.uint8)[:, : width * channels]
    samples = samples.reshape(height, width, channels)

    if color_type == 3:
        samples = _apply_palette(samples[..., 0], chunks, source)
    elif channels == 1:
        samples = samples[..., 0]
    return np.ascontiguousarray(samples), depth


def _apply_palette(indices: np.ndarray, chunks, source) -> np.ndarray:
    palette = next((payload for kind, payload in chunks if kind == b"PLTE"), None)
    if palette is None or len(palette) % 3:
        raise DataFormatError(source, "palette PNG without a valid PLTE chunk")
    colours = np.frombuffer(palette, np.uint8).reshape(-1, 3)
    if indices.max() >= len(colours):
        raise DataFormatError(source, "palette PNG uses an index beyond its PLTE chunk")
    alpha_chunk = next((payload for kind, payload in chunks if kind == b"tRNS"), None)
    if alpha_chunk is not None:
        alpha = np.full((len(colours), 1), 255, np.uint8)
        alpha[: len(alpha_chunk), 0] = np.frombuffer(alpha_chunk, np.uint8)[: len(colours)]
        colours = np.concatenate([colours, alpha], axis=1)
    return colours[indices]


def decode_png(data: bytes, source: str | Path | None = None) -> np.ndarray:
    """Decode PNG bytes; ``source`` only names the file in error messages."""
    return _decode(data, source)[0]


def read_png(path: str | Path) -> np.ndarray:
    """Read a PNG file.

    Returns:
        uint8 (bit depth <= 8) or uint16 array, ``(H, W)`` for gray, ``(H, W, C)`` with
        C = 2 (gray+alpha), 3 (RGB, or palette) or 4 (RGBA, or palette with ``tRNS``).

    Raises:
        DataFormatError: missing, truncated, corrupt, interlaced or unsupported file.
    """
    path = require_file(path)
    return decode_png(path.read_bytes(), path)


# ----------------------------------------------------------------------------- encoding


def _check_image_array(array: np.ndarray, name: str = "array") -> np.ndarray:
    array = np.asarray(array)
    if array.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"{name} must be uint8 or uint16, got {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (2, 3, 4)):
        raise ValueError(f"{name} must be (H, W) or (H, W, C) with C in 1..4, got {array.shape}")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"{name} must not be empty, got shape {array.shape}")
    return array


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (
        struct.pack(">I", len(payload))
        + kind
        + payload
        + struct.pack(">I", zlib.crc32(kind + payload))
    )


def encode_png(array: np.ndarray, level: int = COMPRESSION_LEVEL) -> bytes:
    """Encode ``(H, W)`` or ``(H, W, C)`` (C = 1..4) uint8/uint16 samples as PNG bytes
    (``level``: zlib compression level 0-9; the bytes are a pure function of both)."""
    array = _check_image_array(array)
    height, width = array.shape[:2]
    channels = 1 if array.ndim == 2 else array.shape[2]
    depth = 16 if array.dtype == np.uint16 else 8
    rows = np.ascontiguousarray(array.astype(">u2") if depth == 16 else array)
    rows = rows.view(np.uint8).reshape(height, -1)
    bpp = channels * depth // 8

    left = np.zeros_like(rows)
    left[:, bpp:] = rows[:, :-bpp]
    above = np.zeros_like(rows)
    above[1:] = rows[:-1]
    candidates = np.stack([rows, rows - left, rows - above])  # None, Sub, Up (uint8 wrap)
    cost = np.abs(candidates.view(np.int8).astype(np.int32)).sum(axis=2)
    best = np.argmin(cost, axis=0)  # ties pick the lowest filter type: deterministic
    filtered = candidates[best, np.arange(height)]
    raw = np.concatenate([best.astype(np.uint8)[:, None], filtered], axis=1).tobytes()

    header = struct.pack(
        ">IIBBBBB", width, height, depth, _COLOR_TYPE_OF_CHANNELS[channels], 0, 0, 0
    )
    return (
        PNG_SIGNATURE
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(raw, level))
        + _png_chunk(b"IEND", b"")
    )


def write_png(path: str | Path, array: np.ndarray, level: int = COMPRESSION_LEVEL) -> None:
    """Write ``array`` (see :func:`encode_png`) to ``path``; parent folders are created."""
    data = encode_png(array, level)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


# ----------------------------------------------------------------------------- any image


def to_rgb8(samples: np.ndarray, bit_depth: int | None = None) -> np.ndarray:
    """Any decoded image -> ``(H, W, 3)`` uint8 (alpha dropped, gray repeated, 16 bit scaled)."""
    if samples.ndim == 2:
        samples = samples[..., None]
    if samples.shape[2] in (2, 4):
        samples = samples[..., :-1]
    if samples.shape[2] == 1:
        samples = np.repeat(samples, 3, axis=2)
    if samples.dtype == np.uint16:
        return ((samples.astype(np.uint32) + 128) // 257).astype(np.uint8)
    if bit_depth is not None and bit_depth < 8:
        return (samples.astype(np.uint16) * 255 // ((1 << bit_depth) - 1)).astype(np.uint8)
    return np.ascontiguousarray(samples)
