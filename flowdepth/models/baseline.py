"""Variant I: monodepth2 (ResNet-18 + DepthDecoder) and PWC-Net side by side, no exchange.

PWC-Net follows Sun et al. (CVPR 2018): its own 6-level feature pyramid (16, 32, 64, 96, 128,
196 channels at 1/2 .. 1/64), estimators at 1/64 .. 1/4 on ``LeakyReLU(correlation(c1,
warp(c2)))`` with max displacement 4 (features scaled per pixel first, see
``ModelConfig.cost_volume_norm``), deconv upsampling, context network, bilinear x4. Flow
is in pixels of each level (the original predicts flow/20 and rescales before warping).
"""

from __future__ import annotations

import torch
from torch import nn

from .depth_decoder import DepthDecoder
from .encoder import ResnetEncoder
from .exchange import cost_volume, warp_to_first
from .flow_decoder import ContextNetwork, DenseFlowEstimator, estimator_in_channels
from .layers import (
    LEAKY_SLOPE,
    FramePairing,
    conv_leaky,
    kaiming_init,
    normalise_image,
    upsample_flow,
)
from .outputs import FlowDepthOutput
from .stacked import stacked_dense_forward

PYRAMID_CHANNELS = (16, 32, 64, 96, 128, 196)
ESTIMATOR_LEVELS = (5, 4, 3, 2, 1)  # pyramid indices 1/64 .. 1/4, coarse to fine


class FeaturePyramid(nn.Module):
    """Three 3x3 convs per level (the first with stride 2), LeakyReLU 0.1.

    Forward:
        image: (N, 3, H, W) in [0, 1] (normalised as in monodepth2 inside).

    Returns:
        six features, 1/2 .. 1/64, with ``PYRAMID_CHANNELS`` channels.
    """

    def __init__(self):
        super().__init__()
        levels = []
        channels = 3
        for width in PYRAMID_CHANNELS:
            levels.append(
                nn.Sequential(
                    conv_leaky(channels, width, stride=2),
                    conv_leaky(width, width),
                    conv_leaky(width, width),
                )
            )
            channels = width
        self.levels = nn.ModuleList(levels)
        kaiming_init(self, "leaky_relu", LEAKY_SLOPE)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        x = normalise_image(image)
        features = []
        for level in self.levels:
            x = level(x)
            features.append(x)
        return features


class PWCNet(nn.Module):
    """PWC-Net over 5 estimator levels (1/64 .. 1/4) with context network.

    Forward:
        image_t, image_t1: (B, 3, H, W) in [0, 1], H and W multiples of 32.
        bidirectional: also estimate t+1 -> t in the same batched pass.

    Returns:
        ``(forward, backward)``: flow pyramids finest first, ``[(B, 2, H, W), 1/4, 1/8, 1/16,
        1/32, 1/64]``, each in pixels of its own resolution; ``backward`` is ``None`` unless
        ``bidirectional``.
    """

    def __init__(self, max_displacement: int = 4, normalise_cost_features: bool = True):
        super().__init__()
        self.max_displacement = max_displacement
        self.normalise_cost_features = normalise_cost_features
        cost_channels = (2 * max_displacement + 1) ** 2
        self.pyramid = FeaturePyramid()
        estimators = []
        for order, level in enumerate(ESTIMATOR_LEVELS):
            features = 0 if order == 0 else PYRAMID_CHANNELS[level]
            width = estimator_in_channels(cost_channels, features, order == 0)
            estimators.append(DenseFlowEstimator(width, upsample=order < len(ESTIMATOR_LEVELS) - 1))
        self.estimators = nn.ModuleList(estimators)
        self.context = ContextNetwork(self.estimators[-1].feature_channels)

    def forward(
        self,
        image_t: torch.Tensor,
        image_t1: torch.Tensor,
        bidirectional: bool = False,
        stacked: bool = False,
        pyramid: list[torch.Tensor] | None = None,
    ) -> tuple[list[torch.Tensor], list[torch.Tensor] | None]:
        """``stacked``: estimators through :func:`stacked_dense_forward` (inference speed).
        ``pyramid``: precomputed ``self.pyramid(torch.cat([image_t, image_t1]))`` (sequences
        reuse each frame's features); the images then only give the batch size."""
        batch = image_t.shape[0]
        pairing = FramePairing(batch, bidirectional)
        if pyramid is None:
            pyramid = self.pyramid(torch.cat([image_t, image_t1]))
        up_flow = up_feat = None
        flows: list[torch.Tensor] = []
        for order, level in enumerate(ESTIMATOR_LEVELS):
            first, second = pairing.first(pyramid[level]), pairing.second(pyramid[level])
            if up_flow is not None:
                second = warp_to_first(second, up_flow)
            cost = cost_volume(
                first,
                second,
                None,
                None,
                self.max_displacement,
                normalise=self.normalise_cost_features,
            )
            inputs = [cost] if order == 0 else [cost, first, up_flow, up_feat]
            estimator = self.estimators[order]
            last = order == len(ESTIMATOR_LEVELS) - 1
            if stacked:
                finer = None if last else tuple(pyramid[level - 1].shape[-2:])
                flow, up_flow, up_feat = stacked_dense_forward(
                    estimator,
                    torch.cat(inputs, dim=1),
                    up_flow,
                    self.context if last else None,
                    finer,
                )
                flows.insert(0, flow)
                continue
            flow, features = estimator(torch.cat(inputs, dim=1), up_flow)
            if last:
                flow = flow + self.context(features)
            else:
                finer = pyramid[level - 1].shape[-2:]
                up_flow, up_feat = estimator.upsample(flow, features, (finer[0], finer[1]))
            flows.insert(0, flow)
        flows.insert(0, upsample_flow(flows[0], 4))
        forward = [f[:batch] for f in flows]
        backward = [f[batch:] for f in flows] if bidirectional else None
        return forward, backward


class MonodepthPWCBaseline(nn.Module):
    """Variant I: separate monodepth2 depth network and PWC-Net; the parameter count is their sum."""

    def __init__(self, max_displacement: int = 4, normalise_cost_features: bool = True):
        super().__init__()
        self.depth_encoder = ResnetEncoder()
        self.depth_decoder = DepthDecoder(self.depth_encoder.num_ch_enc)
        self.pwc = PWCNet(max_displacement, normalise_cost_features)

    def forward(
        self,
        image_t: torch.Tensor,
        image_t1: torch.Tensor,
        backward: bool = False,
        with_disp_t1: bool = True,
        fast: bool = False,
        pyramid: list[torch.Tensor] | None = None,
        flow: bool = True,
    ) -> FlowDepthOutput:
        """``fast``/``pyramid``: see :meth:`PWCNet.forward` (``stacked``/``pyramid``).
        ``flow=False`` runs the depth network only (``flow == []``)."""
        batch = image_t.shape[0]
        frames = torch.cat([image_t, image_t1]) if with_disp_t1 else image_t
        disps = self.depth_decoder(self.depth_encoder(frames))
        forward_flow, flow_backward = [], None
        if flow:
            forward_flow, flow_backward = self.pwc(
                image_t, image_t1, bidirectional=backward, stacked=fast, pyramid=pyramid
            )
        return FlowDepthOutput(
            disp_t=[d[:batch] for d in disps],
            disp_t1=[d[batch:] for d in disps] if with_disp_t1 else [],
            flow=forward_flow,
            flow_backward=flow_backward,
        )
