"""Velodyne point clouds projected to sparse depth maps (monodepth2's ``generate_depth_map``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .calib import calib_entry, read_calib_file
from .errors import DataFormatError, require_file


def load_velodyne_points(path: str | Path) -> np.ndarray:
    """(N, 4) float32 points (x, y, z, 1) from a KITTI velodyne ``.bin`` (x, y, z, reflectance)."""
    path = require_file(path)
    # Checked on the byte count: np.fromfile drops a trailing partial float, so a float count
    # would miss a scan cut 13 to 15 bytes short (it reads as one point fewer).
    size = path.stat().st_size
    if size % 16:
        raise DataFormatError(
            path,
            f"truncated velodyne scan: {size} bytes is not a multiple of 4 float32 values "
            "(16 bytes per point: x, y, z, reflectance)",
        )
    raw = np.fromfile(path, dtype="<f4")
    points = raw.reshape(-1, 4).astype(np.float32)
    points[:, 3] = 1.0
    return points


def generate_depth_map(
    calib_dir: str | Path, velo_filename: str | Path, cam: int = 2, vel_depth: bool = False
) -> np.ndarray:
    """Project a velodyne scan into camera ``cam``'s rectified image.

    Reads ``calib_cam_to_cam.txt`` (``S_rect_02``, ``R_rect_00``, ``P_rect_0X``) and
    ``calib_velo_to_cam.txt`` (``R``, ``T``) from ``calib_dir``. As monodepth2: points
    behind the velodyne (x < 0) are dropped, pixel = round(projection) - 1 (KITTI's
    MATLAB-style 1-based rounding), depth = camera z (or velodyne x with ``vel_depth``).
    Where several points land on one pixel the nearest is kept (monodepth2's intent; its
    ``sub2ind`` can also merge the last and first pixels of adjacent rows).

    Returns:
        (H, W) float32 depth in metres, 0 where no point landed; (H, W) from ``S_rect_02``.
    """
    calib_dir = Path(calib_dir)
    cam_path = calib_dir / "calib_cam_to_cam.txt"
    velo_path = calib_dir / "calib_velo_to_cam.txt"
    cam2cam = read_calib_file(cam_path)
    velo2cam_calib = read_calib_file(velo_path)
    velo2cam = np.eye(4)
    velo2cam[:3, :3] = calib_entry(velo2cam_calib, "R", 9, velo_path).reshape(3, 3)
    velo2cam[:3, 3] = calib_entry(velo2cam_calib, "T", 3, velo_path)
    width, height = calib_entry(cam2cam, "S_rect_02", 2, cam_path).astype(np.int64)
    cam2rect = np.eye(4)
    cam2rect[:3, :3] = calib_entry(cam2cam, "R_rect_00", 9, cam_path).reshape(3, 3)
    projection = calib_entry(cam2cam, f"P_rect_0{cam}", 12, cam_path).reshape(3, 4)
    velo_to_image = projection @ cam2rect @ velo2cam

    velo = load_velodyne_points(velo_filename).astype(np.float64)
    velo = velo[velo[:, 0] >= 0]
    image_points = velo @ velo_to_image.T
    z = image_points[:, 2]
    in_front = z > 0
    velo, image_points, z = velo[in_front], image_points[in_front], z[in_front]
    u = np.round(image_points[:, 0] / z) - 1
    v = np.round(image_points[:, 1] / z) - 1
    depth_values = velo[:, 0] if vel_depth else z
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, depth_values = (
        u[inside].astype(np.int64),
        v[inside].astype(np.int64),
        depth_values[inside],
    )

    depth = np.full(int(width) * int(height), np.inf)
    np.minimum.at(depth, v * int(width) + u, depth_values)
    depth[~np.isfinite(depth)] = 0.0
    depth[depth < 0] = 0.0
    return depth.reshape(int(height), int(width)).astype(np.float32)
