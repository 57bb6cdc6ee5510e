"""Optical flow and depth ground-truth files: Middlebury ``.flo``, KITTI flow and depth PNGs.

Flow convention everywhere: ``flow[y, x] = (u, v)`` in pixels, ``u`` along the width, and
``frame2(p + flow(p)) ≈ frame1(p)``.

KITTI flow PNG (devkit ``io_flow.h``): 3-channel uint16, ``u = (R - 2**15) / 64``,
``v = (G - 2**15) / 64``, ``B > 0`` marks a valid pixel; invalid pixels decode to flow 0.
KITTI depth PNG (depth-completion devkit): 1-channel uint16, ``depth = value / 256`` metres,
0 = no measurement.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .errors import DataFormatError, require_file
from .png import read_png, write_png

FLO_MAGIC = 202021.25
FLO_UNKNOWN_THRESHOLD = 1e9  # Middlebury: components above this mean "unknown"
KITTI_FLOW_OFFSET = 2.0**15
KITTI_FLOW_SCALE = 64.0
KITTI_DEPTH_SCALE = 256.0


def _check_flow(flow: np.ndarray, dtype=np.float32) -> np.ndarray:
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2 or flow.shape[0] == 0 or flow.shape[1] == 0:
        raise ValueError(f"flow must be (H, W, 2) with H, W > 0, got shape {flow.shape}")
    return flow.astype(dtype, copy=False)


# ----------------------------------------------------------------------------- .flo


def read_flo(path: str | Path) -> np.ndarray:
    """Read a Middlebury ``.flo`` file.

    Returns:
        (H, W, 2) float32, channel 0 = u. Unknown values (> 1e9) are kept as stored;
        use :func:`flo_valid_mask` to mask them.
    """
    path = require_file(path)
    data = path.read_bytes()
    if len(data) < 12:
        raise DataFormatError(path, f"truncated .flo: {len(data)} bytes, header needs 12")
    magic, width, height = struct.unpack("<fii", data[:12])
    if magic != np.float32(FLO_MAGIC):
        raise DataFormatError(path, f"bad .flo magic {magic!r} (expected {FLO_MAGIC})")
    if width <= 0 or height <= 0:
        raise DataFormatError(path, f"bad .flo size {width}x{height}")
    expected = 12 + width * height * 2 * 4
    if len(data) != expected:
        raise DataFormatError(
            path, f"wrong .flo length {len(data)} bytes for {width}x{height} (expected {expected})"
        )
    flow = np.frombuffer(data, "<f4", offset=12).reshape(height, width, 2)
    return flow.astype(np.float32)


def flo_valid_mask(flow: np.ndarray) -> np.ndarray:
    """(H, W) bool: both components finite and below the Middlebury unknown threshold."""
    return np.all(np.isfinite(flow) & (np.abs(flow) < FLO_UNKNOWN_THRESHOLD), axis=2)


def write_flo(path: str | Path, flow: np.ndarray) -> None:
    """Write (H, W, 2) flow as a Middlebury ``.flo`` file (little-endian float32)."""
    flow = _check_flow(flow)
    height, width = flow.shape[:2]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    header = struct.pack("<fii", FLO_MAGIC, width, height)
    path.write_bytes(header + np.ascontiguousarray(flow, dtype="<f4").tobytes())


# ----------------------------------------------------------------------------- KITTI flow


def decode_kitti_flow(
    samples: np.ndarray, source: str | Path | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Decoded KITTI flow PNG samples (H, W, 3) uint16 -> (flow (H, W, 2) float32, valid (H, W))."""
    if samples.dtype != np.uint16 or samples.ndim != 3 or samples.shape[2] != 3:
        kind = f"{samples.dtype} with shape {samples.shape}"
        raise DataFormatError(source, f"KITTI flow PNG must be 16-bit 3-channel (RGB), got {kind}")
    valid = samples[..., 2] > 0
    flow = (samples[..., :2].astype(np.float32) - KITTI_FLOW_OFFSET) / KITTI_FLOW_SCALE
    flow[~valid] = 0.0
    return flow, valid


def read_kitti_flow(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI 2015 flow PNG.

    Returns:
        flow: (H, W, 2) float32 in pixels (0 where invalid); valid: (H, W) bool.

    Raises:
        DataFormatError: missing/corrupt file, or not a 16-bit 3-channel PNG.
    """
    return decode_kitti_flow(read_png(path), path)


def encode_kitti_flow(flow: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 2) flow (+ (H, W) valid) -> (H, W, 3) uint16 KITTI samples (1/64 px steps).

    Values are rounded to the nearest 1/64 px and clipped to the encodable ±512 px;
    non-finite flow is written as invalid.
    """
    flow = _check_flow(flow, np.float64)
    finite = np.all(np.isfinite(flow), axis=2)
    if valid is None:
        valid = np.ones(flow.shape[:2], bool)
    valid = np.asarray(valid, bool)
    if valid.shape != flow.shape[:2]:
        raise ValueError(f"valid must be {flow.shape[:2]}, got {valid.shape}")
    valid = valid & finite
    # float64: near 2**15 a float32 has only 1/256 resolution, too coarse for exact rounding
    coded = np.where(finite[..., None], flow, 0.0) * KITTI_FLOW_SCALE
    coded = coded + KITTI_FLOW_OFFSET
    coded = np.clip(np.rint(coded), 0, 65535).astype(np.uint16)
    return np.concatenate([coded, valid[..., None].astype(np.uint16)], axis=2)


def write_kitti_flow(path: str | Path, flow: np.ndarray, valid: np.ndarray | None = None) -> None:
    """Write flow (H, W, 2) and valid (H, W) bool (default: all valid) as a KITTI flow PNG."""
    write_png(path, encode_kitti_flow(flow, valid))


# ----------------------------------------------------------------------------- KITTI depth


def read_kitti_depth(path: str | Path) -> np.ndarray:
    """Read a KITTI depth PNG: (H, W) float32 metres, 0 = invalid.

    Raises:
        DataFormatError: missing/corrupt file, or not a 16-bit single-channel PNG.
    """
    samples = read_png(path)
    if samples.dtype != np.uint16 or samples.ndim != 2:
        raise DataFormatError(
            path,
            f"KITTI depth PNG must be 16-bit single-channel, got {samples.dtype} "
            f"with shape {samples.shape}",
        )
    return samples.astype(np.float32) / KITTI_DEPTH_SCALE


def write_kitti_depth(path: str | Path, depth: np.ndarray) -> None:
    """Write (H, W) depth in metres as a KITTI depth PNG (1/256 m steps, max ~256 m).

    Non-finite or non-positive depth is written as 0 (invalid); depth beyond the encodable
    range is clipped to 65535 / 256 m.
    """
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2 or depth.size == 0:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    good = np.isfinite(depth) & (depth > 0)
    coded = np.where(good, np.clip(np.rint(depth * KITTI_DEPTH_SCALE), 1, 65535), 0)
    write_png(path, coded.astype(np.uint16))


def write_kitti_disparity(path: str | Path, disparity: np.ndarray) -> None:
    """Write (H, W) disparity in pixels as a KITTI disparity PNG (``disp_0/``): the encoding
    of the depth PNG, uint16 ``value / 256``, 0 = invalid."""
    write_kitti_depth(path, disparity)
