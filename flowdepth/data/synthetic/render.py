"""Render frames and exact per-pair ground truth of one sequence.

Depth is the z-depth of the first surface along each pixel-centre ray; the world ends at
the config's ``sky_depth``: anything deeper is sky, and sky pixels get that depth. Flow t -> t+1 moves each pixel's surface point with its object (the
world for static things, the box's own motion for moving ones) and projects it into
camera t+1. Sky lies at infinity, so its flow is the rotation-only flow. A point is
non-occluded when it lands inside image t+1 and the ray of camera t+1 through its
(sub-pixel) landing position hits the same primitive at the same depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import SyntheticConfig
from .geometry import apply_matrix, pixel_grid, subpixel_grid
from .raycast import SKY, Hits, cast_rays
from .scene import Sequence
from .shading import shade

_DEPTH_TOLERANCE = 1e-6  # relative: the same point cast from two cameras, in float64


@dataclass
class FrameRender:
    """image (H, W, 3) uint8; depth (H, W) float64 m (sky = sky_depth); sky (H, W) bool;
    hits: the pixel-centre ray hits (N = H*W)."""

    image: np.ndarray
    depth: np.ndarray
    sky: np.ndarray
    hits: Hits


@dataclass
class PairTruth:
    """Ground truth of frames t -> t+1.

    flow: (H, W, 2) float64 pixels (0 where not valid_occ); valid_occ: (H, W) bool, the
    point is in front of camera t+1; valid_noc: (H, W) bool, also visible in image t+1;
    object_map: (H, W) uint8, 1..M = independently moving object, 0 = static (rigid) scene.
    """

    flow: np.ndarray
    valid_occ: np.ndarray
    valid_noc: np.ndarray
    object_map: np.ndarray


def pixel_angle(config: SyntheticConfig) -> float:
    """Angular size of one pixel at the image centre, radians."""
    return 2.0 / (config.fx * config.width + config.fy * config.height)


def render_frame(sequence: Sequence, frame: int, config: SyntheticConfig) -> FrameRender:
    """Colour, depth and hits of ``frame``; colour averages supersample**2 rays per pixel."""
    H, W = config.height, config.width
    camera = sequence.cameras[frame]
    centres = pixel_grid(H, W)
    hits = cast_rays(sequence, frame, camera, centres, config.sky_depth)
    s = config.supersample
    if s == 1:
        colour = shade(sequence, hits, camera.ray_directions(centres), pixel_angle(config))
    else:
        samples = subpixel_grid(H, W, s)
        sample_hits = cast_rays(sequence, frame, camera, samples, config.sky_depth)
        sample_colour = shade(
            sequence, sample_hits, camera.ray_directions(samples), pixel_angle(config) / s
        )
        colour = sample_colour.reshape(H * W, s * s, 3).mean(axis=1)
    image = np.rint(colour.reshape(H, W, 3) * 255.0).astype(np.uint8)
    sky = (hits.primitive == SKY).reshape(H, W)
    depth = np.where(sky, config.sky_depth, hits.depth.reshape(H, W))
    return FrameRender(image=image, depth=depth, sky=sky, hits=hits)


def surface_points_world(
    sequence: Sequence, frame: int, hits: Hits, target_frame: int
) -> np.ndarray:
    """World position at ``target_frame`` of each hit point seen at ``frame``, (N, 3)
    (NaN for sky). Static primitives stay put; moving boxes carry their points along."""
    boxes = sequence.boxes
    points = np.full_like(hits.local, np.nan)
    ground = hits.primitive == 0
    points[ground] = hits.local[ground]
    on_box = hits.primitive > 0
    index = hits.primitive[on_box] - 1
    centers, rotations = boxes.state(target_frame)
    points[on_box] = np.einsum("nij,nj->ni", rotations[index], hits.local[on_box]) + centers[index]
    return points


def pair_truth(
    sequence: Sequence, frame: int, render: FrameRender, config: SyntheticConfig
) -> PairTruth:
    """Exact flow, occlusion and object masks from ``frame`` to ``frame + 1``."""
    H, W = config.height, config.width
    hits = render.hits
    camera = sequence.cameras[frame]
    target = sequence.cameras[frame + 1]
    pixels = pixel_grid(H, W)
    sky = hits.primitive == SKY

    points = target.to_camera(surface_points_world(sequence, frame, hits, frame + 1))
    sky_dirs = apply_matrix(
        camera.ray_directions(pixels[sky]), target.rotation.T
    )  # into camera t+1
    points[sky] = sky_dirs
    in_front = points[:, 2] > 1e-3
    landing = np.zeros_like(pixels)
    landing[in_front] = target.project(points[in_front])
    flow = np.where(in_front[:, None], landing - pixels, 0.0)

    inside = in_front & np.all((landing >= 0) & (landing <= [W - 1, H - 1]), axis=1)
    check = np.flatnonzero(inside)
    seen = cast_rays(sequence, frame + 1, target, landing[check], config.sky_depth)
    expected_depth = points[check, 2]
    same = seen.primitive == hits.primitive[check]
    close = np.abs(seen.depth - expected_depth) <= _DEPTH_TOLERANCE * np.maximum(
        expected_depth, 1.0
    )
    visible = np.zeros(len(pixels), bool)
    visible[check] = same & (close | (seen.primitive == SKY))

    moving_ids = np.zeros(len(sequence.boxes) + 1, np.uint8)
    moving = np.flatnonzero(sequence.boxes.moving)
    moving_ids[moving + 1] = np.arange(1, len(moving) + 1)
    object_map = np.where(hits.primitive > 0, moving_ids[np.maximum(hits.primitive, 0)], 0)
    return PairTruth(
        flow=flow.reshape(H, W, 2),
        valid_occ=in_front.reshape(H, W),
        valid_noc=visible.reshape(H, W),
        object_map=object_map.reshape(H, W).astype(np.uint8),
    )
