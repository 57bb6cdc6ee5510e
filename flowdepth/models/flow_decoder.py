"""PWC-Net decoder parts: the densely connected flow estimator and the context network.

Flow convention (every level, every variant): ``(N, 2, h, w)`` in pixels of that level's own
resolution, channel 0 = u (along W), channel 1 = v. Each estimator predicts a residual on
top of the upsampled flow of the coarser level (the coarsest predicts from scratch).
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import (
    LEAKY_SLOPE,
    autocast_disabled_for,
    bilinear_deconv,
    conv_leaky,
    crop_to,
    float32_flow,
    kaiming_init,
)

DENSE_CHANNELS = (128, 128, 96, 64, 32)
CONTEXT_CHANNELS = (128, 128, 128, 96, 64, 32)
CONTEXT_DILATIONS = (1, 2, 4, 8, 16, 1)
# Random flow predictors start with outputs of a few pixels instead of tens; keeps the first
# warps of a fresh network inside the image.
FLOW_PREDICTOR_GAIN = 0.1


class DenseFlowEstimator(nn.Module):
    """PWC-Net dense block: 128, 128, 96, 64, 32 channels, each output concatenated onto its input.

    Args:
        in_channels: cost volume + first-frame features (+ 2 up-flow + 2 up-feature channels).
        upsample: build the 4x4 stride-2 deconvolutions that carry flow and features to the
            next finer level (not needed at the finest level).
    """

    def __init__(self, in_channels: int, upsample: bool):
        super().__init__()
        self.in_channels = in_channels
        convs = []
        channels = in_channels
        for width in DENSE_CHANNELS:
            convs.append(conv_leaky(channels, width))
            channels += width
        self.dense = nn.ModuleList(convs)
        self.feature_channels = channels
        self.predict_flow = nn.Conv2d(channels, 2, 3, 1, 1)
        kaiming_init(self, "leaky_relu", LEAKY_SLOPE)
        with torch.no_grad():
            self.predict_flow.weight.mul_(FLOW_PREDICTOR_GAIN)
        self.upflow = bilinear_deconv(2, value_scale=2.0) if upsample else None
        self.upfeat = nn.ConvTranspose2d(channels, 2, 4, 2, 1) if upsample else None
        if self.upfeat is not None:
            kaiming_init(self.upfeat, "leaky_relu", LEAKY_SLOPE)

    def forward(
        self, x: torch.Tensor, up_flow: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Args:
            x: (N, in_channels, h, w) estimator input.
            up_flow: (N, 2, h, w) flow of the coarser level in pixels here, or ``None``.

        Returns:
            flow: (N, 2, h, w) in pixels; features: (N, feature_channels, h, w).
        """
        for conv in self.dense:
            x = torch.cat([conv(x), x], dim=1)
        flow = float32_flow(self.predict_flow(x))
        if up_flow is not None:
            flow = flow + up_flow
        return flow, x

    def upsample(
        self, flow: torch.Tensor, features: torch.Tensor, size: tuple[int, int]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Deconvolve ``flow (N, 2, h, w)`` and ``features`` to the next level, cropped to ``size``.

        Returns:
            up_flow: (N, 2, *size) in pixels of the finer level; up_feat: (N, 2, *size).
        """
        return self.upsample_flow(flow, size), crop_to(self.upfeat(features), size)

    def upsample_flow(self, flow: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """The flow half of :meth:`upsample`: ``(N, 2, h, w)`` -> ``(N, 2, *size)`` in pixels of
        the finer level, in ``flow``'s precision (float32 under autocast: see ``float32_flow``)."""
        if self.upflow is None or self.upfeat is None:
            raise RuntimeError("this estimator is the finest level and has no upsampling")
        with autocast_disabled_for(flow):
            return crop_to(self.upflow(flow), size)


class ContextNetwork(nn.Module):
    """PWC-Net context network: dilated 3x3 convs (dilations 1, 2, 4, 8, 16, 1) -> flow residual.

    Forward:
        features: (N, in_channels, h, w) features of the finest estimator.

    Returns:
        (N, 2, h, w) residual added to the finest flow.
    """

    def __init__(self, in_channels: int):
        super().__init__()
        layers = []
        channels = in_channels
        for width, dilation in zip(CONTEXT_CHANNELS, CONTEXT_DILATIONS, strict=True):
            layers.append(conv_leaky(channels, width, dilation=dilation))
            channels = width
        self.layers = nn.Sequential(*layers)
        self.predict_flow = nn.Conv2d(channels, 2, 3, 1, 1)
        kaiming_init(self, "leaky_relu", LEAKY_SLOPE)
        with torch.no_grad():
            self.predict_flow.weight.mul_(FLOW_PREDICTOR_GAIN)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.predict_flow(self.layers(features))


def estimator_in_channels(cost_channels: int, feature_channels: int, first_level: bool) -> int:
    """Estimator input width: cost volume + features (+ up flow 2 + up features 2 below the top)."""
    return cost_channels + feature_channels + (0 if first_level else 4)
