"""KITTI calibration text files (``calib_cam_to_cam.txt``, ``calib_velo_to_cam.txt``).

Format: one ``key: values`` entry per line, values space-separated floats (or free text,
as in ``calib_time``). ``P_rect_0X`` is the (3, 4) rectified projection of camera X in
pixels of the ``S_rect_0X`` = (width, height) image.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DataFormatError, require_file


def read_calib_file(path: str | Path) -> dict[str, np.ndarray | str]:
    """Parse a KITTI calib file: float arrays where the values are numbers, else the text."""
    path = require_file(path)
    data: dict[str, np.ndarray | str] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        if ":" not in line:
            raise DataFormatError(path, f"line {number} is not 'key: values': {line!r}")
        key, value = line.split(":", 1)
        value = value.strip()
        try:
            data[key.strip()] = np.array([float(v) for v in value.split()], dtype=np.float64)
        except ValueError:
            data[key.strip()] = value
    return data


def calib_entry(calib: dict, key: str, size: int, path: str | Path) -> np.ndarray:
    """``calib[key]`` as a float array of ``size`` values, or a DataFormatError naming ``path``."""
    value = calib.get(key)
    if not isinstance(value, np.ndarray) or value.size != size:
        raise DataFormatError(path, f"calib entry {key!r} missing or not {size} numbers")
    return value


def read_rectified_intrinsics(
    path: str | Path, camera: int = 2
) -> tuple[np.ndarray, tuple[int, int]]:
    """(3, 3) K of camera ``camera`` from ``P_rect_0X`` and its image size (width, height)."""
    calib = read_calib_file(path)
    projection = calib_entry(calib, f"P_rect_0{camera}", 12, path).reshape(3, 4)
    width, height = calib_entry(calib, f"S_rect_0{camera}", 2, path)
    return projection[:, :3].copy(), (int(round(width)), int(round(height)))


def _format(values) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(values, np.float64).ravel())


def write_cam_to_cam(
    path: str | Path, K: np.ndarray, width: int, height: int, cameras=(0, 2)
) -> None:
    """Write a ``calib_cam_to_cam.txt`` for ideal, already rectified cameras.

    Each listed camera gets K, no distortion, identity rotations, zero translation and
    ``P_rect_0X = [K | 0]`` for a ``width`` x ``height`` image.
    """
    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 0.000000000e+00"]
    projection = np.concatenate([K, np.zeros((3, 1))], axis=1)
    for cam in cameras:
        lines += [
            f"S_0{cam}: {_format([width, height])}",
            f"K_0{cam}: {_format(K)}",
            f"D_0{cam}: {_format(np.zeros(5))}",
            f"R_0{cam}: {_format(np.eye(3))}",
            f"T_0{cam}: {_format(np.zeros(3))}",
            f"S_rect_0{cam}: {_format([width, height])}",
            f"R_rect_0{cam}: {_format(np.eye(3))}",
            f"P_rect_0{cam}: {_format(projection)}",
        ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def write_velo_to_cam(path: str | Path, rotation: np.ndarray, translation: np.ndarray) -> None:
    """Write a ``calib_velo_to_cam.txt``: X_cam = R X_velo + T."""
    lines = [
        "calib_time: 01-Jan-2000 00:00:00",
        f"R: {_format(rotation)}",
        f"T: {_format(translation)}",
        "delta_f: 0.000000000e+00 0.000000000e+00",
        "delta_c: 0.000000000e+00 0.000000000e+00",
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
