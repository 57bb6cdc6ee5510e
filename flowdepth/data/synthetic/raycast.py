"""Vectorised ray casting against the ground plane and oriented boxes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Camera, apply_matrix
from .scene import Sequence

SKY, GROUND = -1, 0
_NEAR = 1e-3  # clip plane and smallest hit depth, metres


@dataclass
class Hits:
    """First hit of N rays.

    depth: (N,) ray parameter = depth along the casting camera's z axis (inf for sky).
    primitive: (N,) int: -1 sky, 0 ground, i + 1 for box i.
    face_axis: (N,) int: local axis (0, 1, 2) of the box face hit; -1 for ground and sky.
    local: (N, 3) hit point in the primitive's own coordinates (world for the ground,
        box-local for boxes; NaN for sky).
    cosine: (N,) |cos| of the angle between ray and surface normal (1 for sky).
    """

    depth: np.ndarray
    primitive: np.ndarray
    face_axis: np.ndarray
    local: np.ndarray
    cosine: np.ndarray


_CORNER_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float
)
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1])


def _visible_outline(corners: np.ndarray) -> np.ndarray:
    """Vertices of the part of a box (corners (8, 3), camera coordinates) in front of the
    clip plane z = _NEAR: the corners in front plus the edges' crossings of the plane."""
    front = corners[:, 2] >= _NEAR
    if front.all() or not front.any():
        return corners[front]
    a, b = corners[_EDGES[:, 0]], corners[_EDGES[:, 1]]
    crossing = (a[:, 2] >= _NEAR) != (b[:, 2] >= _NEAR)
    a, b = a[crossing], b[crossing]
    t = (_NEAR - a[:, 2]) / (b[:, 2] - a[:, 2])
    return np.concatenate([corners[front], a + t[:, None] * (b - a)])


class _RayIndex:
    """Rays sorted by image row, so a box's projected rectangle selects its rays cheaply."""

    def __init__(self, pixels: np.ndarray) -> None:
        self.pixels = pixels
        self.order = np.argsort(pixels[:, 1], kind="stable")
        self.sorted_v = pixels[self.order, 1]

    def candidates(self, camera: Camera, corners_world: np.ndarray) -> np.ndarray:
        """Indices of the rays inside the projected bounding rectangle of the box's part in
        front of the camera (a superset of the rays that can hit it)."""
        outline = _visible_outline(camera.to_camera(corners_world))
        if len(outline) == 0:
            return np.empty(0, np.int64)
        projected = camera.project(outline)
        lo, hi = projected.min(axis=0) - 1.0, projected.max(axis=0) + 1.0
        first, last = np.searchsorted(self.sorted_v, [lo[1], hi[1]], side="left")
        rows = self.order[first:last]
        u = self.pixels[rows, 0]
        return np.sort(rows[(u >= lo[0]) & (u <= hi[0])])


def _slab(o_local: np.ndarray, d_local: np.ndarray, half: np.ndarray):
    """Entry parameter (N,) and entry face axis (N,) of rays into an axis-aligned box;
    entry = inf where the ray misses or starts inside. Column-wise: numpy reductions over
    a length-3 axis are slow."""
    enters, exits = [], []
    for axis in range(3):
        d = d_local[:, axis]
        d = np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1 = (-half[axis] - o_local[axis]) / d
        t2 = (half[axis] - o_local[axis]) / d
        enters.append(np.minimum(t1, t2))
        exits.append(np.maximum(t1, t2))
    t_enter = np.maximum(np.maximum(enters[0], enters[1]), enters[2])
    t_exit = np.minimum(np.minimum(exits[0], exits[1]), exits[2])
    axis = np.where(enters[0] == t_enter, 0, np.where(enters[1] == t_enter, 1, 2))
    hit = (t_enter <= t_exit) & (t_enter > _NEAR)
    return np.where(hit, t_enter, np.inf), axis


def cast_rays(
    sequence: Sequence, frame: int, camera: Camera, pixels: np.ndarray, max_depth: float = np.inf
) -> Hits:
    """Cast one ray per pixel position (N, 2) from ``camera`` into the scene at ``frame``.

    Hits deeper than ``max_depth`` (the far end of the world) count as sky.
    """
    n = len(pixels)
    directions = camera.ray_directions(pixels)
    origin = camera.center
    depth = np.full(n, np.inf)
    primitive = np.full(n, SKY, np.int64)
    face_axis = np.full(n, -1, np.int64)
    local = np.full((n, 3), np.nan)
    cosine = np.ones(n)

    down = directions[:, 1] > 1e-12
    t_ground = np.where(down, -origin[1] / np.where(down, directions[:, 1], 1.0), np.inf)
    ground = np.isfinite(t_ground) & (t_ground > _NEAR)
    depth[ground] = t_ground[ground]
    primitive[ground] = GROUND
    local[ground] = origin + t_ground[ground, None] * directions[ground]
    lengths = np.sqrt(directions[:, 0] ** 2 + directions[:, 1] ** 2 + directions[:, 2] ** 2)
    cosine[ground] = directions[ground, 1] / lengths[ground]

    boxes = sequence.boxes
    centers, rotations = boxes.state(frame)
    ray_index = _RayIndex(pixels)
    for index in range(len(boxes)):
        half = boxes.half_extents[index]
        corners_world = apply_matrix(_CORNER_SIGNS * half, rotations[index]) + centers[index]
        rays = ray_index.candidates(camera, corners_world)
        if len(rays) == 0:
            continue
        o_local = (origin - centers[index]) @ rotations[index]
        d_local = apply_matrix(directions[rays], rotations[index].T)
        t_enter, axis = _slab(o_local, d_local, half)
        hit = t_enter < depth[rays]
        if not np.any(hit):
            continue
        rays, t_enter, axis, d_hit = rays[hit], t_enter[hit], axis[hit], d_local[hit]
        depth[rays] = t_enter
        primitive[rays] = index + 1
        face_axis[rays] = axis
        local[rays] = o_local + t_enter[:, None] * d_hit
        cosine[rays] = (
            np.abs(np.choose(axis, (d_hit[:, 0], d_hit[:, 1], d_hit[:, 2]))) / lengths[rays]
        )
    beyond = depth > max_depth
    depth[beyond], primitive[beyond], face_axis[beyond] = np.inf, SKY, -1
    local[beyond], cosine[beyond] = np.nan, 1.0
    return Hits(depth, primitive, face_axis, local, cosine)
