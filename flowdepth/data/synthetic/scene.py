"""A seeded description of one driving sequence: street layout, boxes and camera trajectory.

Everything solid except the ground is an oriented box (yaw about the vertical axis):
buildings along both sides, poles, signs, parked cars and independently moving cars. A box
moves with constant velocity and yaw rate (zero for static ones), so its pose at any frame
is known exactly, which is what makes the ground-truth flow exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import SyntheticConfig
from .geometry import Camera, intrinsics_matrix, rot_x, rot_y, rot_z

BUILDING, CAR, POLE, SIGN = 0, 1, 2, 3


@dataclass(frozen=True)
class Boxes:
    """B oriented boxes. Arrays: centers (B, 3) at frame 0, half_extents (B, 3), yaw0 (B,),
    velocity (B, 3) m/frame, yaw_rate (B,) rad/frame, kind (B,) in {BUILDING, CAR, POLE,
    SIGN}, color (B, 3) and accent (B, 3) in [0, 1], pattern (B, 4) kind-specific texture
    parameters, texture_seed (B,) int."""

    centers: np.ndarray
    half_extents: np.ndarray
    yaw0: np.ndarray
    velocity: np.ndarray
    yaw_rate: np.ndarray
    kind: np.ndarray
    color: np.ndarray
    accent: np.ndarray
    pattern: np.ndarray
    texture_seed: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @property
    def moving(self) -> np.ndarray:
        """(B,) bool: boxes that move independently of the world."""
        return np.any(self.velocity != 0, axis=1) | (self.yaw_rate != 0)

    def state(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """Box poses at ``frame``: centers (B, 3) and rotations local->world (B, 3, 3)."""
        centers = self.centers + self.velocity * frame
        yaw = self.yaw0 + self.yaw_rate * frame
        c, s = np.cos(yaw), np.sin(yaw)
        rotations = np.zeros((len(yaw), 3, 3))
        rotations[:, 0, 0], rotations[:, 0, 2] = c, s
        rotations[:, 1, 1] = 1.0
        rotations[:, 2, 0], rotations[:, 2, 2] = -s, c
        return centers, rotations


@dataclass(frozen=True)
class Sequence:
    """One sequence: the boxes, the road layout and a camera per frame."""

    boxes: Boxes
    cameras: list[Camera]
    road_half_width: float
    ground_seed: int
    sky_seed: int


def _trajectory(rng: np.random.Generator, config: SyntheticConfig, lane_x: float, K: np.ndarray):
    frames = np.arange(config.frames_per_sequence, dtype=np.float64)
    speed = rng.uniform(config.min_speed, config.max_speed)

    def wave(amplitude: float, min_period: float, max_period: float) -> np.ndarray:
        period = rng.uniform(min_period, max_period)
        return amplitude * np.sin(2 * np.pi * frames / period + rng.uniform(0, 2 * np.pi))

    x = lane_x + wave(rng.uniform(0.1, 0.35), 25, 60)
    y = -config.camera_height + wave(0.02, 4, 9)  # bumps
    yaw = wave(np.deg2rad(rng.uniform(1.0, 4.0)), 20, 50)  # small turns
    pitch = wave(np.deg2rad(0.6), 5, 11)
    roll = wave(np.deg2rad(0.4), 6, 13)
    cameras = [
        Camera(
            K, rot_y(yaw[t]) @ rot_x(pitch[t]) @ rot_z(roll[t]), np.array([x[t], y[t], speed * t])
        )
        for t in range(len(frames))
    ]
    return cameras, speed


def _box(
    kind, center, half, color, accent, pattern, seed, yaw0=0.0, velocity=(0, 0, 0), yaw_rate=0.0
):
    return dict(
        kind=kind,
        centers=np.asarray(center, float),
        half_extents=np.asarray(half, float),
        color=np.asarray(color, float),
        accent=np.asarray(accent, float),
        pattern=np.asarray(pattern, float),
        texture_seed=int(seed),
        yaw0=float(yaw0),
        velocity=np.asarray(velocity, float),
        yaw_rate=float(yaw_rate),
    )


def _buildings(rng, side: float, street_edge: float, z_start: float, z_end: float) -> list[dict]:
    boxes = []
    z = z_start
    palette = np.array(
        [
            [0.55, 0.27, 0.2],
            [0.75, 0.68, 0.55],
            [0.5, 0.5, 0.52],
            [0.8, 0.75, 0.7],
            [0.45, 0.35, 0.3],
        ]
    )
    while z < z_end:
        length = rng.uniform(6.0, 16.0)
        if rng.random() < 0.12:  # a gap between buildings
            z += rng.uniform(3.0, 8.0)
        depth = rng.uniform(8.0, 14.0)
        height = rng.uniform(5.0, 18.0)
        front = street_edge + rng.uniform(0.0, 1.5)
        center_x = side * (front + depth / 2)
        base = palette[rng.integers(len(palette))] * rng.uniform(0.85, 1.15)
        accent = np.array([0.12, 0.16, 0.22]) * rng.uniform(0.7, 1.4)  # window glass
        brick = float(rng.random() < 0.5)
        pattern = [rng.uniform(2.5, 4.0), rng.uniform(0.35, 0.55), rng.uniform(2.8, 3.4), brick]
        boxes.append(
            _box(
                BUILDING,
                [center_x, -height / 2, z + length / 2],
                [depth / 2, height / 2, length / 2],
                np.clip(base, 0, 1),
                accent,
                pattern,
                rng.integers(1 << 30),
            )
        )
        z += length
    return boxes


def _street_furniture(rng, side: float, x: float, z_start: float, z_end: float) -> list[dict]:
    boxes = []
    z = z_start + rng.uniform(0, 10)
    while z < z_end:
        height = rng.uniform(3.5, 5.0)
        grey = rng.uniform(0.35, 0.6)
        boxes.append(
            _box(
                POLE,
                [side * x, -height / 2, z],
                [0.07, height / 2, 0.07],
                [grey] * 3,
                [grey * 0.7] * 3,
                [0, 0, 0, 0],
                rng.integers(1 << 30),
            )
        )
        if rng.random() < 0.5:
            colour = [[0.8, 0.1, 0.1], [0.1, 0.25, 0.7], [0.9, 0.75, 0.1]][rng.integers(3)]
            boxes.append(
                _box(
                    SIGN,
                    [side * (x - 0.35), -height + 0.4, z],
                    [0.35, 0.35, 0.03],
                    colour,
                    [0.95] * 3,
                    [0.08, 0, 0, 0],
                    rng.integers(1 << 30),
                    yaw0=rng.uniform(-0.2, 0.2),
                )
            )
        z += rng.uniform(12.0, 25.0)
    return boxes


def _car(rng, x, z, velocity=(0.0, 0.0, 0.0), yaw_rate=0.0):
    length, width, height = rng.uniform(3.8, 4.8), rng.uniform(1.6, 1.9), rng.uniform(1.4, 1.7)
    colour = rng.uniform(0.1, 0.9, 3)
    return _box(
        CAR,
        [x, -height / 2, z],
        [width / 2, height / 2, length / 2],
        colour,
        [0.08, 0.1, 0.12],
        [0.62, 0, 0, 0],
        rng.integers(1 << 30),
        yaw0=rng.uniform(-0.05, 0.05),
        velocity=velocity,
        yaw_rate=yaw_rate,
    )


def make_sequence(config: SyntheticConfig, sequence_index: int) -> Sequence:
    """The scene of sequence ``sequence_index``, a pure function of (config, index)."""
    rng = np.random.default_rng([config.seed, sequence_index])
    W, H = config.width, config.height
    K = intrinsics_matrix(config.fx * W, config.fy * H, config.cx * W, config.cy * H)
    road_half = rng.uniform(3.4, 4.6)
    lane_x = road_half / 2
    cameras, speed = _trajectory(rng, config, lane_x, K)
    z_end = cameras[-1].center[2] + 110.0
    sidewalk = rng.uniform(2.5, 4.5)
    boxes: list[dict] = []
    for side in (-1.0, 1.0):
        boxes += _buildings(rng, side, road_half + sidewalk, -15.0, z_end)
        boxes += _street_furniture(rng, side, road_half + 0.6, -5.0, z_end - 40)
    span = cameras[-1].center[2]
    for _ in range(config.num_static_objects):
        side = rng.choice([-1.0, 1.0])
        boxes.append(_car(rng, side * (road_half + 1.2), rng.uniform(6.0, span + 40.0)))
    for i in range(config.num_moving_objects):
        yaw_rate = rng.uniform(-0.005, 0.005)
        if i % 2 == 0:  # ahead of us in our lane, roughly our speed: stays in view
            z0 = rng.uniform(9.0, 25.0)
            v = speed + rng.uniform(-0.05, 0.35)
            boxes.append(
                _car(
                    rng,
                    lane_x + rng.uniform(-0.3, 0.3),
                    z0,
                    (rng.uniform(-0.03, 0.03), 0, v),
                    yaw_rate,
                )
            )
        else:  # oncoming in the other lane
            v = -rng.uniform(0.3, 1.0)
            z0 = rng.uniform(20.0, 20.0 + (speed - v) * config.frames_per_sequence * 0.8)
            boxes.append(_car(rng, -lane_x + rng.uniform(-0.3, 0.3), z0, (0, 0, v), yaw_rate))
    stacked = {key: np.array([box[key] for box in boxes]) for key in boxes[0]}
    return Sequence(
        boxes=Boxes(**stacked),
        cameras=cameras,
        road_half_width=float(road_half),
        ground_seed=int(rng.integers(1 << 30)),
        sky_seed=int(rng.integers(1 << 30)),
    )
