"""Pairs with a known flow, made from one training frame: the self-supervised matching term.

Every real training pair of the synthetic (and KITTI) data has a flow that the first frame's
appearance mostly predicts (the camera drives forward), so a short unsupervised run learns
that prior instead of reading the cost volume (docs/training.md). A pair ``(J, I)`` where
``J(p) = I(p + G(p))`` for a random smooth field ``G`` has the exact flow ``G`` from ``J``
to ``I``, which nothing in ``J`` alone predicts; a supervised term on such pairs teaches the
flow branch to match, with no ground truth from the dataset.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from flowdepth_ops import backward_warp, backward_warp_mask

# The random field's parts, as fractions of ``max_motion``: a translation, a zoom about a
# random centre (forward and backward camera motion), and a coarse random field (objects).
ZOOM_SHARE = 0.6
NOISE_SHARE = 0.3
NOISE_GRID = (3, 4)


def random_motion_field(
    batch: int,
    height: int,
    width: int,
    max_motion: float,
    *,
    device: torch.device | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """A smooth random flow field per sample, ``(batch, 2, height, width)`` in pixels.

    The sum of a translation uniform in ``[-max_motion, max_motion]`` per axis, a zoom about
    a random centre whose largest displacement in the image is up to ``ZOOM_SHARE *
    max_motion``, and a bicubically upsampled ``NOISE_GRID`` field of up to ``NOISE_SHARE *
    max_motion``. Drawn on the CPU from ``generator`` (torch's global one when ``None``).
    """

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator) * 2 - 1

    translation = uniform(batch, 2, 1, 1) * max_motion
    centre = (uniform(batch, 2, 1, 1) * 0.5 + 0.5) * torch.tensor([width, height]).view(1, 2, 1, 1)
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=torch.float32),
        torch.arange(width, dtype=torch.float32),
        indexing="ij",
    )
    offset = torch.stack([xs, ys])[None] - centre  # (B, 2, H, W) from the zoom centre
    reach = offset.norm(dim=1, keepdim=True).amax(dim=(2, 3), keepdim=True).clamp_min(1.0)
    zoom = uniform(batch, 1, 1, 1) * ZOOM_SHARE * max_motion / reach
    noise = uniform(batch, 2, *NOISE_GRID) * NOISE_SHARE * max_motion
    noise = F.interpolate(noise, size=(height, width), mode="bicubic", align_corners=True)
    field = translation + zoom * offset + noise
    return field.to(device) if device is not None else field


def known_flow_pair(
    image: torch.Tensor, max_motion: float, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(first, flow, valid)`` such that the flow from ``first`` to ``image`` is ``flow``.

    Args:
        image: (B, 3, H, W) the second frame of the pair.
        max_motion: scale of :func:`random_motion_field`, pixels.

    Returns:
        first: (B, 3, H, W) ``image`` sampled at ``p + flow(p)`` (border padding);
        flow: (B, 2, H, W) pixels; valid: (B, 1, H, W) float, 1 where ``p + flow(p)`` lies
        inside ``image`` (the rest of ``first`` is smeared border, not a match).
    """
    batch, _, height, width = image.shape
    flow = random_motion_field(
        batch, height, width, max_motion, device=image.device, generator=generator
    ).to(image.dtype)
    first = backward_warp(image, flow, "border")
    return first, flow, backward_warp_mask(flow).to(image.dtype)
