"""Rotations, camera poses and pinhole projection used by the renderer.

Frames: x right, y down, z forward (the KITTI camera convention) for both the camera and
the world; the ground is the plane y = 0, so the camera sits at y = -camera_height.
A pose ``T_wc`` maps camera coordinates to world coordinates: ``X_w = R_wc X_c + c``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def rot_x(angle: float) -> np.ndarray:
    """Pitch: rotation about the x axis, (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """Yaw about the (downward) y axis, (3, 3); positive turns +z towards +x (right)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle: float) -> np.ndarray:
    """Roll: rotation about the z axis, (3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def apply_matrix(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """``points @ matrix.T`` for (N, 3) points and a (3, 3) matrix (einsum: numpy's matmul
    is several times slower for this skinny shape)."""
    return np.einsum("nj,ij->ni", points, matrix)


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) pinhole K in pixels; pixel centres sit at integer coordinates."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Camera:
    """One camera pose: ``K`` (3, 3) pixels, ``rotation`` R_wc (3, 3), ``center`` (3,) world."""

    K: np.ndarray
    rotation: np.ndarray
    center: np.ndarray

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) T_wc, camera to world."""
        pose = np.eye(4)
        pose[:3, :3] = self.rotation
        pose[:3, 3] = self.center
        return pose

    def ray_directions(self, pixels: np.ndarray) -> np.ndarray:
        """World ray directions through ``pixels`` (N, 2) (u, v), scaled so that the ray
        parameter equals depth along the camera z axis: (N, 3)."""
        homogeneous = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1)
        return apply_matrix(homogeneous, self.rotation @ np.linalg.inv(self.K))

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera coordinates (N, 3)."""
        return apply_matrix(points - self.center, self.rotation.T)

    def project(self, points_camera: np.ndarray) -> np.ndarray:
        """Camera points (N, 3) with z > 0 -> pixels (N, 2)."""
        z = points_camera[:, 2:3]
        K = self.K
        u = (
            K[0, 0] * points_camera[:, 0] / z[:, 0]
            + K[0, 1] * points_camera[:, 1] / z[:, 0]
            + K[0, 2]
        )
        v = K[1, 1] * points_camera[:, 1] / z[:, 0] + K[1, 2]
        return np.stack([u, v], axis=1)


def pixel_grid(height: int, width: int) -> np.ndarray:
    """(H*W, 2) pixel-centre coordinates (u, v), row-major."""
    v, u = np.meshgrid(
        np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij"
    )
    return np.stack([u.ravel(), v.ravel()], axis=1)


def subpixel_grid(height: int, width: int, samples: int) -> np.ndarray:
    """(H*W*s*s, 2) sample positions, s*s per pixel on a regular grid inside the pixel,
    ordered pixel-major (the s*s samples of a pixel are consecutive)."""
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    oy, ox = np.meshgrid(offsets, offsets, indexing="ij")
    centres = pixel_grid(height, width)
    return (centres[:, None, :] + np.stack([ox.ravel(), oy.ravel()], axis=1)[None]).reshape(-1, 2)
