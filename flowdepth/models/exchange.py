"""Exchange blocks between the depth and flow branches (paper Sec. III-A, III-C).

- :class:`D2FFusion`: ``Φ = conv1x1(Φ_en ⊕ Φ_depth)``.
- :class:`DualHeadMaskNet`: paper Eq. 2, K masks per frame and level.
- :func:`warp_to_first`: frame-t+1 features/masks warped into frame t by the coarser flow.
- :func:`cost_volume`: ``LeakyReLU_0.1(correlation(Ψ_t, Ψ̄_t, d))`` with Ψ = M ⊗ Φ when masks
  are given (fused ``dual_head_correlation``, never materialising the K*C channels).
- :class:`F2DBlock`: ``Φ̃_depth = conv3x3(Φ_depth ⊕ C_0)`` with ``C_0`` the zero-displacement
  correlation of min-max normalised ``Φ_t`` and ``warp(Φ_t+1, F)``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flowdepth_ops import (
    backward_warp,
    backward_warp_mask,
    correlation,
    dual_head_correlation,
    dual_head_product,
)

from .config import MASK_ACTIVATIONS
from .layers import LEAKY_SLOPE, kaiming_init

NORMALISE_EPS = 1e-6


def rms_normalise(x: torch.Tensor) -> torch.Tensor:
    """Divide each sample of ``x (N, C, h, w)`` by its root mean square over (C, h, w)."""
    return x * torch.rsqrt(x.square().mean(dim=(1, 2, 3), keepdim=True) + NORMALISE_EPS)


class D2FFusion(nn.Module):
    """1x1 fusion of encoder and depth features (D2F); without depth it is a 1x1 projection.

    With ``normalise_inputs`` each input is divided by its per-sample RMS before the
    concatenation (:func:`rms_normalise`; a deviation from the paper, which is silent on
    scales). The depth decoder's features grow as stage 1 trains it (RMS 1.4 at
    initialisation, 13 at 1/4 after 10 steps), while the 1x1 convolution and the flow branch
    behind it are initialised for unit-scale inputs: unnormalised, an untrained flow branch
    starts stage 2 predicting flows of ~90 px.

    Forward:
        encoder_feature: (N, C_en, h, w); depth_feature: (N, C_depth, h, w) or ``None``
        when built with ``depth_channels=0``.

    Returns:
        Φ: (N, out_channels, h, w).
    """

    def __init__(
        self,
        encoder_channels: int,
        depth_channels: int,
        out_channels: int,
        normalise_inputs: bool = True,
    ):
        super().__init__()
        self.uses_depth = depth_channels > 0
        self.normalise_inputs = normalise_inputs
        self.conv = nn.Conv2d(encoder_channels + depth_channels, out_channels, 1)
        kaiming_init(self, "linear")

    def forward(
        self, encoder_feature: torch.Tensor, depth_feature: torch.Tensor | None
    ) -> torch.Tensor:
        inputs = [encoder_feature]
        if self.uses_depth:
            if depth_feature is None:
                raise ValueError("D2FFusion built with depth channels needs depth_feature")
            inputs.append(depth_feature)
        if self.normalise_inputs:
            inputs = [rms_normalise(x) for x in inputs]
        return self.conv(torch.cat(inputs, dim=1) if len(inputs) > 1 else inputs[0])


class DualHeadMaskNet(nn.Module):
    """One level of paper Eq. 2: ``M = σ(C3(ReLU(C3(Φ_en)) ⊕ up(M_prev)))`` (no ``up`` at level 1).

    ``activation="softmax"`` replaces the K independent sigmoids by a softmax over the K heads,
    so the masks of each pixel share one unit (a documented deviation: with sigmoids nothing
    keeps the masks from all shrinking towards 0 together, which scales the cost volume
    ``Σ_k M_k M̄_k Φ·Φ̄`` and Ψ to nothing; see docs/training.md).

    Forward:
        encoder_feature: (N, C_en, h, w); previous: (N, K, h/2, w/2) masks of the coarser level
        or ``None`` at the coarsest level.

    Returns:
        (N, K, h, w) masks in (0, 1).
    """

    def __init__(
        self,
        encoder_channels: int,
        hidden_channels: int,
        heads: int,
        first: bool,
        activation: str = "sigmoid",
    ):
        super().__init__()
        if activation not in MASK_ACTIVATIONS:
            raise ValueError(f"activation must be one of {MASK_ACTIVATIONS}, got {activation!r}")
        self.first = first
        self.activation = activation
        self.embed = nn.Conv2d(encoder_channels, hidden_channels, 3, 1, 1)
        self.head = nn.Conv2d(hidden_channels + (0 if first else heads), heads, 3, 1, 1)
        kaiming_init(self, "relu")

    def forward(self, encoder_feature: torch.Tensor, previous: torch.Tensor | None) -> torch.Tensor:
        x = F.relu(self.embed(encoder_feature))
        if not self.first:
            if previous is None:
                raise ValueError("masks of the coarser level are required below level 1")
            up = F.interpolate(previous, size=x.shape[-2:], mode="bilinear", align_corners=False)
            x = torch.cat([x, up], dim=1)
        logits = self.head(x)
        return torch.softmax(logits, dim=1) if self.activation == "softmax" else logits.sigmoid()


def pixel_normalise(x: torch.Tensor) -> torch.Tensor:
    """Scale each pixel's feature vector of ``x (N, C, h, w)`` to unit RMS over its C channels.

    The correlation (a mean over channels) of two such vectors is their cosine similarity:
    1 for a perfect match, whatever scale the features have. All-zero vectors (samples
    warped from outside the image) stay zero.
    """
    return F.normalize(x, dim=1, eps=NORMALISE_EPS) * x.shape[1] ** 0.5


def warp_to_first(x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward-warp second-frame ``x (N, C, h, w)`` by ``flow (N, 2, h, w)``; samples outside
    the image are zeroed (PWC-Net's warp mask). The result has the warp's dtype (bfloat16 for
    bfloat16 features at inference under autocast, the float32 mask does not promote it)."""
    warped = backward_warp(x, flow)
    return warped * backward_warp_mask(flow).to(warped.dtype)


def cost_volume(
    first: torch.Tensor,
    second: torch.Tensor,
    first_masks: torch.Tensor | None,
    second_masks: torch.Tensor | None,
    max_displacement: int,
    normalise: bool = False,
) -> torch.Tensor:
    """``LeakyReLU_0.1`` of the correlation of Ψ_t and Ψ̄_t (paper Eq. 1).

    Args:
        first, second: (N, C, h, w) Φ_t and the (already warped) Φ̄_t.
        first_masks, second_masks: (N, K, h, w) dual-head masks, or both ``None``.
        normalise: correlate :func:`pixel_normalise`-d Φ (the masks still weight them).

    Returns:
        (N, (2d+1)^2, h, w).
    """
    if normalise:
        first, second = pixel_normalise(first), pixel_normalise(second)
    if first_masks is None:
        cost = correlation(first, second, max_displacement)
    else:
        cost = dual_head_correlation(first, first_masks, second, second_masks, max_displacement)
    return F.leaky_relu(cost, LEAKY_SLOPE)


def first_frame_features(features: torch.Tensor, masks: torch.Tensor | None) -> torch.Tensor:
    """Ψ_t = M ⊗ Φ (``(N, K*C, h, w)``) with masks, else Φ itself: what the estimator reads."""
    return features if masks is None else dual_head_product(features, masks)


def min_max_normalise(x: torch.Tensor) -> torch.Tensor:
    """Scale each sample of ``x (N, C, h, w)`` to [0, 1] over all of (C, h, w)."""
    low = x.amin(dim=(1, 2, 3), keepdim=True)
    high = x.amax(dim=(1, 2, 3), keepdim=True)
    return (x - low) / (high - low + NORMALISE_EPS)


class F2DBlock(nn.Module):
    """Flow-to-depth refinement of one level.

    The 3x3 conv starts as the exact identity on the depth features: ``dirac`` on the depth
    channels and zero weights on ``C_0``. Adding F2D in training stage 3 then starts from the
    depth decoder that stages 1-2 trained, and an untrained block changes nothing; the
    ``C_0`` weights still receive gradients, so training moves them off zero.

    Forward:
        depth_feature: (N, C_d, h, w) Φ_depth of the first frames.
        first, second: (N, C, h, w) fused features Φ_t, Φ_t+1 of the flow branch that feeds F2D.
        flow: (N, 2, h, w) that branch's flow of this level, first -> second, in pixels.

    Returns:
        Φ̃_depth: (N, C_d, h, w).
    """

    def __init__(self, depth_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(depth_channels + 1, depth_channels, 3, 1, 1)
        with torch.no_grad():
            self.conv.weight.zero_()
            nn.init.dirac_(self.conv.weight[:, :depth_channels])
            self.conv.bias.zero_()

    def forward(
        self,
        depth_feature: torch.Tensor,
        first: torch.Tensor,
        second: torch.Tensor,
        flow: torch.Tensor,
    ) -> torch.Tensor:
        warped = warp_to_first(second, flow)
        similarity = correlation(min_max_normalise(first), min_max_normalise(warped), 0)
        return self.conv(torch.cat([depth_feature, similarity], dim=1))
