"""Surface colours: road and sidewalk, facades with bricks and windows, cars, poles, signs, sky.

Lighting is baked per face in each object's own frame (a face keeps its brightness when a
car turns), so a surface point has the same colour in every frame it is seen in.
"""

from __future__ import annotations

import numpy as np

from .raycast import GROUND, SKY, Hits
from .scene import BUILDING, CAR, POLE, SIGN, Sequence
from .textures import (
    band_coverage,
    fractal_noise,
    mix,
    octave_weight,
    periodic_coverage,
    value_noise,
)

# brightness per (face axis, side): -x, +x / top, bottom / -z, +z
_FACE_LIGHT = np.array([[0.78, 0.92], [1.12, 0.5], [0.85, 0.7]])


def _ground(x, z, footprint, sequence: Sequence):
    seed = sequence.ground_seed
    road_half = sequence.road_half_width
    grain = fractal_noise(x, z, seed, footprint, 2.0, 10)
    patches = fractal_noise(x, z, seed + 1, footprint, 14.0, 3)
    asphalt = (0.34 + 0.32 * grain + 0.18 * patches)[:, None] * np.array([1.0, 1.0, 1.04])
    edge = band_coverage(np.abs(x), road_half - 0.35, road_half - 0.2, footprint)
    dashes = band_coverage(x, -0.08, 0.08, footprint) * periodic_coverage(
        z, 9.0, 0.0, 3.0, footprint
    )
    road = mix(asphalt, np.array([0.88, 0.88, 0.85]), np.maximum(edge, dashes) * 0.9)

    grout = np.maximum(
        periodic_coverage(x, 0.6, 0.0, 0.035, footprint),
        periodic_coverage(z, 0.6, 0.0, 0.035, footprint),
    )
    tiles = 1.0 + 0.5 * fractal_noise(x, z, seed + 2, footprint, 1.5, 9) - 0.35 * grout
    sidewalk = tiles[:, None] * np.array([0.62, 0.6, 0.56])
    on_sidewalk = np.clip((np.abs(x) - road_half) / np.maximum(footprint, 1e-9) + 0.5, 0.0, 1.0)
    return mix(road, sidewalk, on_sidewalk)


def _face_coordinates(local, axis, half):
    """In-face coordinates (along, height above the box bottom) in metres."""
    along = np.where(axis == 0, local[:, 2], local[:, 0])
    height = half[:, 1] - local[:, 1]  # y points down: the bottom face is at +half_y
    roof = axis == 1
    height = np.where(roof, local[:, 2], height)
    return along, height


def _buildings(along, height, top, footprint, box_half, color, accent, pattern, seed):
    wall = color * (1.0 + 0.5 * fractal_noise(along, height, seed, footprint, 3.0, 10))[:, None]
    brick_h, brick_w = 0.075, 0.25
    row = np.floor(height / brick_h)
    shifted = along + 0.5 * brick_w * np.mod(row, 2)
    mortar = np.maximum(
        periodic_coverage(height, brick_h, 0.0, 0.014, footprint),
        periodic_coverage(shifted, brick_w, 0.0, 0.014, footprint),
    )
    per_brick = (value_noise(np.floor(shifted / brick_w), row, seed + 5) - 0.5) * octave_weight(
        brick_h, footprint
    )
    bricks = wall * (1.0 + 0.35 * per_brick)[:, None]
    bricks = mix(bricks, np.array([0.7, 0.68, 0.64]), mortar * 0.8)
    wall = np.where(pattern[:, 3:4] > 0.5, bricks, wall)

    period, fraction, floor_height = pattern[:, 0], pattern[:, 1], pattern[:, 2]
    width = period * fraction
    columns = periodic_coverage(
        along, period, (period - width) / 2, (period + width) / 2, footprint
    )
    rows = periodic_coverage(height, floor_height, 0.9, 2.3, footprint)
    rows = rows * band_coverage(height, 2.5, 2 * box_half[:, 1] - 0.8, footprint)
    glass = (
        accent * (1.0 + 0.8 * fractal_noise(along, height, seed + 3, footprint, 1.2, 5))[:, None]
    )
    return mix(wall, glass, columns * rows * (~top))


def _cars(height, along, top, footprint, box_half, color, accent, pattern, seed):
    body = color * (1.0 + 0.35 * fractal_noise(along, height, seed, footprint, 1.0, 8))[:, None]
    full = 2 * box_half[:, 1]
    glass = band_coverage(height, pattern[:, 0] * full, full - 0.06, footprint) * (~top)
    shade = band_coverage(height, -1.0, 0.35, footprint) * (~top)
    out = mix(
        body,
        accent * (1.0 + 0.6 * fractal_noise(along, height, seed + 1, footprint, 0.8, 5))[:, None],
        glass,
    )
    return mix(out, np.array([0.05, 0.05, 0.05]), shade * 0.85)


def _signs(local, axis, footprint, box_half, color, accent, pattern, seed):
    border = pattern[:, 0]
    inner = band_coverage(local[:, 0], -box_half[:, 0] + border, box_half[:, 0] - border, footprint)
    inner = inner * band_coverage(
        local[:, 1], -box_half[:, 1] + border, box_half[:, 1] - border, footprint
    )
    stripe = band_coverage(local[:, 1] - 0.5 * local[:, 0], -0.05, 0.05, footprint)
    face = mix(accent, color, inner * (1 - 0.8 * stripe))
    back = (
        np.array([0.5, 0.5, 0.52])
        * (1.0 + 0.3 * fractal_noise(local[:, 0], local[:, 1], seed, footprint, 0.5, 5))[:, None]
    )
    return np.where((axis == 2)[:, None] & (local[:, 2] < 0)[:, None], face, back)


def _sky(directions, footprint_angle, seed):
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    elevation = -unit[:, 1]
    azimuth = np.arctan2(unit[:, 0], unit[:, 2])
    base = mix(
        np.array([0.82, 0.86, 0.92]),
        np.array([0.36, 0.56, 0.86]),
        np.clip(elevation * 2.5, 0.0, 1.0),
    )
    clouds = fractal_noise(azimuth * 12.0, elevation * 12.0, seed, footprint_angle * 12.0, 1.5, 6)
    return base + 0.6 * np.maximum(clouds, 0.0)[:, None]


def shade(sequence: Sequence, hits: Hits, directions: np.ndarray, pixel_angle: float) -> np.ndarray:
    """Linear RGB in [0, 1] of every hit, (N, 3).

    Args:
        directions: (N, 3) the world ray directions the hits came from.
        pixel_angle: angular size of one sample (radians), sets the footprint.
    """
    colours = np.zeros((len(hits.depth), 3))
    lengths = np.linalg.norm(directions, axis=1)
    footprint = hits.depth * lengths * pixel_angle / np.maximum(hits.cosine, 0.03)

    sky = hits.primitive == SKY
    colours[sky] = _sky(directions[sky], pixel_angle, sequence.sky_seed)
    ground = hits.primitive == GROUND
    colours[ground] = _ground(
        hits.local[ground, 0], hits.local[ground, 2], footprint[ground], sequence
    )

    boxes = sequence.boxes
    index = hits.primitive - 1
    for kind in (BUILDING, CAR, POLE, SIGN):
        sel = np.flatnonzero((hits.primitive > 0) & (boxes.kind[np.maximum(index, 0)] == kind))
        if len(sel) == 0:
            continue
        b = index[sel]
        local, axis, fp = hits.local[sel], hits.face_axis[sel], footprint[sel]
        half = boxes.half_extents[b]
        along, height = _face_coordinates(local, axis, half)
        top = axis == 1
        args = (fp, half, boxes.color[b], boxes.accent[b], boxes.pattern[b], boxes.texture_seed[b])
        if kind == BUILDING:
            colour = _buildings(along, height, top, *args)
        elif kind == CAR:
            colour = _cars(height, along, top, *args)
        elif kind == POLE:
            colour = (
                boxes.color[b]
                * (1.0 + 0.4 * fractal_noise(along, height, boxes.texture_seed[b], fp, 0.6, 6))[
                    :, None
                ]
            )
        else:
            colour = _signs(local, axis, *args)
        side = (local[np.arange(len(sel)), axis] > 0).astype(np.int64)
        colours[sel] = colour * _FACE_LIGHT[axis, side][:, None]
    return np.clip(colours, 0.0, 1.0)
