"""Binary PPM (P6) / PGM (P5) images, 8 or 16 bit (FlyingChairs ships its frames as PPM)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DataFormatError, require_file


def _check_array(array: np.ndarray) -> np.ndarray:
    array = np.asarray(array)
    if array.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"array must be uint8 or uint16, got {array.dtype}")
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise ValueError(f"PPM needs (H, W) or (H, W, 3), got {array.shape}")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise ValueError(f"array must not be empty, got shape {array.shape}")
    return array


def decode_ppm(data: bytes, source: str | Path | None = None) -> np.ndarray:
    """Decode binary PPM (P6) or PGM (P5) bytes to ``(H, W, 3)`` / ``(H, W)`` uint8/uint16."""
    magic = data[:2]
    if magic not in (b"P5", b"P6"):
        raise DataFormatError(source, f"not a binary PPM/PGM file (magic {magic!r})")
    fields: list[int] = []
    pos = 2
    while len(fields) < 3:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if pos < len(data) and data[pos : pos + 1] == b"#":
            newline = data.find(b"\n", pos)
            pos = len(data) if newline < 0 else newline + 1
            continue
        start = pos
        while pos < len(data) and data[pos : pos + 1].isdigit():
            pos += 1
        if start == pos:
            raise DataFormatError(source, "truncated or malformed PPM header")
        fields.append(int(data[start:pos]))
    pos += 1  # exactly one whitespace byte separates the header from the samples
    width, height, maxval = fields
    if not 0 < maxval < 65536:
        raise DataFormatError(source, f"PPM maxval {maxval} outside 1..65535")
    channels = 3 if magic == b"P6" else 1
    dtype = np.dtype(np.uint8) if maxval < 256 else np.dtype(">u2")
    needed = width * height * channels * dtype.itemsize
    if len(data) - pos < needed:
        raise DataFormatError(
            source,
            f"truncated PPM: {len(data) - pos} of {needed} sample bytes for {width}x{height}",
        )
    samples = np.frombuffer(data, dtype, count=width * height * channels, offset=pos)
    samples = samples.astype(np.uint16 if maxval >= 256 else np.uint8)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return samples.reshape(shape)


def read_ppm(path: str | Path) -> np.ndarray:
    """Read a binary PPM (P6, ``(H, W, 3)``) or PGM (P5, ``(H, W)``), uint8 or uint16."""
    path = require_file(path)
    return decode_ppm(path.read_bytes(), path)


def encode_ppm(array: np.ndarray) -> bytes:
    """``(H, W)`` -> P5, ``(H, W, 3)`` -> P6; uint8 (maxval 255) or uint16 (maxval 65535)."""
    array = _check_array(array)
    magic = b"P6" if array.ndim == 3 else b"P5"
    maxval = 65535 if array.dtype == np.uint16 else 255
    header = b"%s\n%d %d\n%d\n" % (magic, array.shape[1], array.shape[0], maxval)
    samples = array.astype(">u2") if array.dtype == np.uint16 else array
    return header + np.ascontiguousarray(samples).tobytes()


def write_ppm(path: str | Path, array: np.ndarray) -> None:
    """Write ``array`` (see :func:`encode_ppm`) to ``path``; parent folders are created."""
    data = encode_ppm(array)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
