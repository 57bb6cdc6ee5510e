"""Pure-torch reference implementations: the oracle every backend is tested against.

Each function here is written for clarity, not speed, and is differentiable through
ordinary autograd. The fast backends (C++/OpenMP, Triton) must reproduce these values and
their gradients.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

PADDING_MODES = ("zeros", "border")


def correlation(
    f1: torch.Tensor, f2: torch.Tensor, max_displacement: int = 4, dilation_patch: int = 1
) -> torch.Tensor:
    """PWC-Net cost volume.

    Args:
        f1: (B, C, H, W) features of the first frame.
        f2: (B, C, H, W) features of the second frame.
        max_displacement: largest displacement d; D = 2 * d + 1.
        dilation_patch: step between sampled displacements, in pixels.

    Returns:
        (B, D*D, H, W): ``out[:, i*D + j, y, x] = mean_c f1[:, c, y, x] * f2[:, c, y + dy, x + dx]``
        with ``dy = (i - d) * dilation_patch``, ``dx = (j - d) * dilation_patch``; samples
        outside the image count as 0.
    """
    batch, channels, height, width = f1.shape
    size = 2 * max_displacement + 1
    reach = max_displacement * dilation_patch
    padded = F.pad(f2, (reach, reach, reach, reach))
    planes = []
    for i in range(size):
        for j in range(size):
            y0 = i * dilation_patch
            x0 = j * dilation_patch
            shifted = padded[:, :, y0 : y0 + height, x0 : x0 + width]
            planes.append((f1 * shifted).sum(dim=1))
    if not planes:
        return f1.new_zeros(batch, 0, height, width)
    return torch.stack(planes, dim=1) / max(channels, 1)


def _pixel_grid(flow: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Absolute sample coordinates (x + u, y + v), each (B, H, W)."""
    _, _, height, width = flow.shape
    ys = torch.arange(height, dtype=flow.dtype, device=flow.device).view(1, height, 1)
    xs = torch.arange(width, dtype=flow.dtype, device=flow.device).view(1, 1, width)
    return xs + flow[:, 0], ys + flow[:, 1]


def backward_warp(x: torch.Tensor, flow: torch.Tensor, padding_mode: str = "zeros") -> torch.Tensor:
    """Bilinear backward warp: ``out[b, c, y, x] = x[b, c](x + u, y + v)``.

    Args:
        x: (B, C, H, W) image or features to sample.
        flow: (B, 2, H, W) displacement in pixels; channel 0 is u (along W), 1 is v.
        padding_mode: ``"zeros"`` (outside pixels are 0) or ``"border"`` (clamped).

    Returns:
        (B, C, H, W), equal to ``grid_sample(x, grid, align_corners=True)`` with the grid
        built from ``flow``. A dimension of size 1 is padded by one pixel first so that
        the normalised grid stays finite; this does not change the sampled values. A NaN
        sample point gives NaN in every channel and passes no gradient. An image with no
        pixels (H or W = 0) gives an empty result, as the other backends do.
    """
    if padding_mode not in PADDING_MODES:
        raise ValueError(f"padding_mode must be one of {PADDING_MODES}, got {padding_mode!r}")
    if x.shape[-2] == 0 or x.shape[-1] == 0:
        # grid_sample refuses empty spatial dimensions, and there is nothing to sample. The
        # empty result stays in the graph of both inputs, so their (empty) gradients exist.
        return x + flow[:, :1]
    gx, gy = _pixel_grid(flow)
    # grid_sample can crash on NaN grids (border mode backward): sample NaN points at the
    # origin and mark them NaN afterwards, so NaN propagates as a value with no gradient.
    # An infinitely far point is outside the image (0 with zeros padding; border clamps it).
    not_a_point = torch.isnan(gx) | torch.isnan(gy)
    far = (torch.isinf(gx) | torch.isinf(gy)) & (padding_mode == "zeros")
    gx = torch.where(not_a_point | far, 0.0, gx)
    gy = torch.where(not_a_point | far, 0.0, gy)
    height, width = x.shape[-2:]
    pad_w, pad_h = int(width == 1), int(height == 1)
    if pad_w or pad_h:
        mode = "constant" if padding_mode == "zeros" else "replicate"
        x = F.pad(x, (0, pad_w, 0, pad_h), mode=mode)
    grid = torch.stack(
        (2.0 * gx / (width + pad_w - 1) - 1.0, 2.0 * gy / (height + pad_h - 1) - 1.0), dim=-1
    )
    out = F.grid_sample(x, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)
    out = torch.where(far.unsqueeze(1), 0.0, out)
    return torch.where(not_a_point.unsqueeze(1), torch.nan, out)


def backward_warp_mask(flow: torch.Tensor) -> torch.Tensor:
    """Validity of each backward-warp sample.

    Args:
        flow: (B, 2, H, W) displacement in pixels.

    Returns:
        (B, 1, H, W) of flow's dtype: 1 where ``0 <= x + u <= W - 1`` and
        ``0 <= y + v <= H - 1``, else 0 (what PWC-Net multiplies warped features by).
    """
    gx, gy = _pixel_grid(flow)
    height, width = flow.shape[-2:]
    inside = (gx >= 0) & (gx <= width - 1) & (gy >= 0) & (gy <= height - 1)
    return inside.unsqueeze(1).to(flow.dtype)


def dual_head_product(features: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Masked dual-head product Ψ = M ⊗ Φ (paper Eq. 2).

    Args:
        features: (B, C, H, W).
        masks: (B, K, H, W).

    Returns:
        (B, K*C, H, W) with ``out[:, k*C + c] = masks[:, k] * features[:, c]``.
    """
    batch, channels, height, width = features.shape
    heads = masks.shape[1]
    return (masks.unsqueeze(2) * features.unsqueeze(1)).reshape(
        batch, heads * channels, height, width
    )


def dual_head_correlation(
    f1: torch.Tensor,
    m1: torch.Tensor,
    f2: torch.Tensor,
    m2: torch.Tensor,
    max_displacement: int = 4,
    dilation_patch: int = 1,
) -> torch.Tensor:
    """``correlation(dual_head_product(f1, m1), dual_head_product(f2, m2))``.

    Args:
        f1, f2: (B, C, H, W) features; m1, m2: (B, K, H, W) masks.

    Returns:
        (B, D*D, H, W).
    """
    return correlation(
        dual_head_product(f1, m1), dual_head_product(f2, m2), max_displacement, dilation_patch
    )


def warp_correlation(
    f1: torch.Tensor,
    f2: torch.Tensor,
    flow: torch.Tensor,
    max_displacement: int = 4,
    dilation_patch: int = 1,
) -> torch.Tensor:
    """``correlation(f1, backward_warp(f2, flow))``; shapes as in those two functions."""
    return correlation(f1, backward_warp(f2, flow), max_displacement, dilation_patch)
