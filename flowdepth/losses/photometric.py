"""Per-pixel photometric dissimilarities: SSIM, SSIM + L1 (monodepth2) and census (UnFlow)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ._checks import check_image_pair

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _box_mean_3x3(x: torch.Tensor) -> torch.Tensor:
    """``F.avg_pool2d(x, 3, 1)`` of ``x (B, C, H, W)`` -> ``(B, C, H - 2, W - 2)``, as two
    separable 3-tap sums of shifted slices: the same values up to rounding, and forward +
    backward of an SSIM 3x faster on CPU at the demo's 4x3x64x192 (torch's CPU average pool
    visits each window on its own)."""
    rows = x[..., :, :-2] + x[..., :, 1:-1] + x[..., :, 2:]
    return (rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]) / 9


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """SSIM dissimilarity map, exactly monodepth2's ``SSIM`` module.

    Statistics use a 3x3 average pool over a reflection-padded (1 pixel) image, with
    ``C1 = 0.01**2`` and ``C2 = 0.03**2`` (images in [0, 1]).

    Args:
        x, y: (B, C, H, W) images, H and W >= 2 (reflection padding needs 2 pixels).

    Returns:
        (B, C, H, W) ``clamp((1 - SSIM) / 2, 0, 1)``: 0 where the images agree.
    """
    check_image_pair(x, "x", y, "y")
    if min(x.shape[-2:]) < 2:
        raise ValueError(f"ssim needs H, W >= 2 for its reflection padding, got {tuple(x.shape)}")
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = _box_mean_3x3(x)
    mu_y = _box_mean_3x3(y)
    sigma_x = _box_mean_3x3(x * x) - mu_x * mu_x
    sigma_y = _box_mean_3x3(y * y) - mu_y * mu_y
    sigma_xy = _box_mean_3x3(x * y) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def photometric_error(
    pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85
) -> torch.Tensor:
    """monodepth2's reprojection error ``alpha * SSIM + (1 - alpha) * L1``.

    Args:
        pred: (B, C, H, W) reconstructed image.
        target: (B, C, H, W) image it should match.
        alpha: weight of the SSIM term.

    Returns:
        (B, 1, H, W) ``alpha * ssim(pred, target).mean(1) + (1 - alpha) * |pred - target|.mean(1)``.
    """
    check_image_pair(pred, "pred", target, "target")
    l1 = (pred - target).abs().mean(1, keepdim=True)
    structural = ssim(pred, target).mean(1, keepdim=True)
    return alpha * structural + (1 - alpha) * l1


def _ternary_transform(image: torch.Tensor, patch_size: int) -> torch.Tensor:
    """(B, 3 or 1, H, W) in [0, 1] -> (B, patch_size**2, H, W) soft signs of neighbour - centre."""
    if image.shape[1] == 3:
        weights = image.new_tensor([0.2989, 0.5870, 0.1140]).view(1, 3, 1, 1)
        gray = (image * weights).sum(1, keepdim=True)
    else:
        gray = image.mean(1, keepdim=True)
    intensities = gray * 255
    batch, _, height, width = intensities.shape
    # unfold gathers the window by copying (a 49-tap identity conv costs 49x more, in float64).
    patches = F.unfold(intensities, patch_size, padding=patch_size // 2)
    patches = patches.view(batch, patch_size * patch_size, height, width)
    difference = patches - intensities
    return difference / torch.sqrt(0.81 + difference * difference)


def census_error(pred: torch.Tensor, target: torch.Tensor, patch_size: int = 7) -> torch.Tensor:
    """Soft ternary-census distance (UnFlow / UFlow), robust to brightness changes.

    Each image is turned to grey (ITU-R 601 weights; or channel mean when C != 3), scaled
    to 0..255, and every pixel is described by ``d / sqrt(0.81 + d**2)`` for the differences
    ``d`` to its ``patch_size**2`` neighbours (zero padding). The soft Hamming distance of
    two descriptors is ``mean_k (t1 - t2)**2 / (0.1 + (t1 - t2)**2)``.

    Args:
        pred, target: (B, C, H, W) images in [0, 1].
        patch_size: odd window size (7 as in UFlow).

    Returns:
        (B, 1, H, W) in [0, 1); the ``patch_size // 2`` border pixels, whose windows leave
        the image, are set to 0 (UnFlow's valid mask).
    """
    check_image_pair(pred, "pred", target, "target")
    if patch_size < 1 or patch_size % 2 == 0:
        raise ValueError(f"patch_size must be a positive odd integer, got {patch_size}")
    difference = _ternary_transform(pred, patch_size) - _ternary_transform(target, patch_size)
    squared = difference * difference
    distance = (squared / (0.1 + squared)).mean(1, keepdim=True)
    border = patch_size // 2
    valid = torch.zeros_like(distance)
    valid[:, :, border : distance.shape[2] - border, border : distance.shape[3] - border] = 1
    return distance * valid
