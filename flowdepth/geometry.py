"""Pinhole-camera geometry for view synthesis (monodepth2's BackprojectDepth / Project3D).

Conventions:
    * Pixel centres lie at integer coordinates ``(x, y)``, ``x`` along W, ``y`` along H — the
      same convention as :func:`flowdepth_ops.backward_warp` (``align_corners=True``).
    * ``K`` and ``inv_K`` are ``(B, 4, 4)`` intrinsics in pixels of the image they are used
      with (monodepth2 layout: the 3x3 intrinsics in the top-left block, 1 on the diagonal).
    * ``T`` is ``(B, 4, 4)``, the rigid transform from frame ``t``'s camera to the source
      camera: a point ``P_t`` (homogeneous, in frame ``t``'s camera) is ``T @ P_t`` in the
      source camera. This is what monodepth2's pose decoder yields for frame +1 (and, with
      ``invert=True``, for frame -1).
"""

from __future__ import annotations

import torch

from flowdepth_ops import backward_warp

PROJECTION_EPS = 1e-7  # monodepth2's guard against division by a zero depth


def _check(name: str, tensor: torch.Tensor, shape: tuple[int | None, ...]) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``tensor`` matches ``shape`` (None = any)."""
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(tensor).__name__}")
    ok = tensor.dim() == len(shape) and all(
        want is None or got == want for got, want in zip(tensor.shape, shape, strict=True)
    )
    if not ok:
        pretty = ", ".join("*" if s is None else str(s) for s in shape)
        raise ValueError(f"{name} must have shape ({pretty}), got {tuple(tensor.shape)}")


def disp_to_depth(
    disp: torch.Tensor, min_depth: float = 0.1, max_depth: float = 100.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Map a sigmoid disparity to depth (monodepth2's ``disp_to_depth``).

    Args:
        disp: (B, 1, H, W) sigmoid output in [0, 1].
        min_depth, max_depth: depth range in metres (or scene units).

    Returns:
        ``(scaled_disp, depth)``, both (B, 1, H, W): ``scaled_disp = 1/max_depth +
        (1/min_depth - 1/max_depth) * disp`` and ``depth = 1 / scaled_disp``.
    """
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp


def pixel_grid(
    height: int, width: int, *, dtype: torch.dtype = torch.float32, device=None
) -> torch.Tensor:
    """Pixel-centre coordinates.

    Returns:
        (1, 2, H, W): channel 0 is x (0..W-1), channel 1 is y (0..H-1).
    """
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack((xs, ys)).unsqueeze(0)


def backproject_depth(depth: torch.Tensor, inv_K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel to a 3D point in its camera (monodepth2 ``BackprojectDepth``).

    Args:
        depth: (B, 1, H, W) depth along the optical axis (z), positive.
        inv_K: (B, 4, 4) inverse intrinsics in pixels of this resolution.

    Returns:
        (B, 4, H, W) homogeneous camera points ``(X, Y, Z, 1)`` with ``Z = depth``.
    """
    _check("depth", depth, (None, 1, None, None))
    batch, _, height, width = depth.shape
    _check("inv_K", inv_K, (batch, 4, 4))
    grid = pixel_grid(height, width, dtype=depth.dtype, device=depth.device)
    ones = torch.ones_like(grid[:, :1])
    homogeneous_pixels = torch.cat((grid, ones), dim=1).reshape(1, 3, height * width)
    rays = inv_K[:, :3, :3].to(depth.dtype) @ homogeneous_pixels  # (B, 3, H*W)
    points = rays * depth.reshape(batch, 1, height * width)
    points = torch.cat((points, torch.ones_like(points[:, :1])), dim=1)
    return points.reshape(batch, 4, height, width)


def project_points(points: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
    """Transform camera points by ``T`` and project them (monodepth2 ``Project3D``).

    Args:
        points: (B, 4, H, W) homogeneous points in frame ``t``'s camera.
        K: (B, 4, 4) intrinsics (pixels) of the target camera.
        T: (B, 4, 4) transform from frame ``t``'s camera to the target camera.

    Returns:
        (B, 2, H, W) pixel coordinates ``(x, y)`` in the target image; unlike monodepth2
        they are not normalised to [-1, 1] (the warp op takes pixels). Points at or behind
        the camera give meaningless coordinates, as in monodepth2.
    """
    _check("points", points, (None, 4, None, None))
    batch, _, height, width = points.shape
    _check("K", K, (batch, 4, 4))
    _check("T", T, (batch, 4, 4))
    projection = (K.to(points.dtype) @ T.to(points.dtype))[:, :3, :]  # (B, 3, 4)
    camera = projection @ points.reshape(batch, 4, height * width)
    pixels = camera[:, :2] / (camera[:, 2:3] + PROJECTION_EPS)
    return pixels.reshape(batch, 2, height, width)


def rigid_flow(
    depth: torch.Tensor, T: torch.Tensor, K: torch.Tensor, inv_K: torch.Tensor
) -> torch.Tensor:
    """Flow induced by camera motion over a static scene, from frame ``t`` to the source.

    Args:
        depth: (B, 1, H, W) depth of frame ``t``.
        T: (B, 4, 4) transform from frame ``t``'s camera to the source camera.
        K, inv_K: (B, 4, 4) intrinsics and their inverse, in pixels of this resolution.

    Returns:
        (B, 2, H, W) flow in pixels: pixel ``p`` of frame ``t`` shows the point seen at
        ``p + flow[p]`` in the source, so ``backward_warp(source, flow)`` synthesises frame t.
    """
    source_pixels = project_points(backproject_depth(depth, inv_K), K, T)
    height, width = depth.shape[-2:]
    return source_pixels - pixel_grid(height, width, dtype=depth.dtype, device=depth.device)


def synthesize_view(
    source: torch.Tensor,
    depth: torch.Tensor,
    T: torch.Tensor,
    K: torch.Tensor,
    inv_K: torch.Tensor,
) -> torch.Tensor:
    """Reconstruct frame ``t`` from a source frame via depth and pose.

    Args:
        source: (B, C, H, W) source image.
        depth, T, K, inv_K: as in :func:`rigid_flow`.

    Returns:
        (B, C, H, W) = ``backward_warp(source, rigid_flow(...), padding_mode="border")``
        (monodepth2 samples with border padding).
    """
    _check("source", source, (depth.shape[0], None, depth.shape[2], depth.shape[3]))
    flow = rigid_flow(depth, T, K, inv_K)
    return backward_warp(source, flow, padding_mode="border")
