"""The flow branch of the shared-encoder network: D2F fusion, dual-head masks, PWC-Net estimators
and context network over four levels (1/32, 1/16, 1/8, 1/4).

This is the unit the EMA teacher copies. It runs one level at a time (:meth:`FlowBranch.step`)
so the depth decoder can run between levels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from .exchange import D2FFusion, DualHeadMaskNet, cost_volume, first_frame_features, warp_to_first
from .flow_decoder import ContextNetwork, DenseFlowEstimator, estimator_in_channels
from .layers import FramePairing
from .stacked import stacked_dense_forward

ENCODER_CHANNELS = (512, 256, 128, 64)  # ResNet-18 at 1/32, 1/16, 1/8, 1/4
DEPTH_CHANNELS = (256, 128, 64, 32)  # depth decoder upconv(i, 0) at the same resolutions


@dataclass
class BranchState:
    """What one level hands to the next, plus the outputs collected so far (coarse to fine)."""

    up_flow: torch.Tensor | None = None
    up_feat: torch.Tensor | None = None
    masks: torch.Tensor | None = None
    flows: list[torch.Tensor] = field(default_factory=list)
    mask_pyramid: list[torch.Tensor] = field(default_factory=list)


@dataclass
class LevelResult:
    """One level's flow and the fused features F2D reads (pair rows, unwarped)."""

    flow: torch.Tensor
    first: torch.Tensor
    second: torch.Tensor


class FlowBranch(nn.Module):
    """D2F + dual-head + PWC-Net flow decoder over 4 levels.

    Args:
        fused_channels: D2F output channels per level, coarse to fine.
        use_depth: D2F fuses depth features (else the 1x1 conv sees encoder features only).
        dual_head: build the mask nets and use Ψ = M ⊗ Φ.
        heads: K, masks per level.
        mask_hidden_channels: width of the first 3x3 conv of each mask net.
        mask_activation: ``"sigmoid"`` (paper Eq. 2) or ``"softmax"`` over the K heads.
        max_displacement: cost-volume range d (D = 2d + 1).
        normalise_fusion_inputs: D2F divides its inputs by their RMS (:class:`D2FFusion`).
        normalise_cost_features: correlate per-pixel normalised features
            (:func:`~flowdepth.models.exchange.cost_volume`).
    """

    num_levels = 4

    def __init__(
        self,
        fused_channels: tuple[int, ...],
        use_depth: bool,
        dual_head: bool,
        heads: int = 2,
        mask_hidden_channels: int = 16,
        mask_activation: str = "softmax",
        max_displacement: int = 4,
        normalise_fusion_inputs: bool = True,
        normalise_cost_features: bool = True,
    ):
        super().__init__()
        if len(fused_channels) != self.num_levels:
            raise ValueError(f"fused_channels needs {self.num_levels} values, got {fused_channels}")
        self.max_displacement = max_displacement
        self.normalise_cost_features = normalise_cost_features
        cost_channels = (2 * max_displacement + 1) ** 2
        self.fusion = nn.ModuleList(
            D2FFusion(e, d if use_depth else 0, c, normalise_fusion_inputs)
            for e, d, c in zip(ENCODER_CHANNELS, DEPTH_CHANNELS, fused_channels, strict=True)
        )
        self.mask_nets = None
        if dual_head:
            self.mask_nets = nn.ModuleList(
                DualHeadMaskNet(e, mask_hidden_channels, heads, level == 0, mask_activation)
                for level, e in enumerate(ENCODER_CHANNELS)
            )
        feature_factor = heads if dual_head else 1
        estimators = []
        for level, channels in enumerate(fused_channels):
            width = estimator_in_channels(cost_channels, feature_factor * channels, level == 0)
            estimators.append(DenseFlowEstimator(width, upsample=level < self.num_levels - 1))
        self.estimators = nn.ModuleList(estimators)
        self.context = ContextNetwork(self.estimators[-1].feature_channels)

    def step(
        self,
        level: int,
        encoder_feature: torch.Tensor,
        depth_feature: torch.Tensor | None,
        pairing: FramePairing,
        state: BranchState,
        stacked: bool = False,
    ) -> LevelResult:
        """Run level ``level`` (0 = 1/32 ... 3 = 1/4) and advance ``state`` in place.

        Args:
            encoder_feature: (2B, C_en, h, w) per-frame encoder features (t rows, then t+1).
            depth_feature: (2B, C_d, h, w) per-frame Φ_depth, or ``None`` without D2F.
            pairing: which per-frame rows form (first, second) pairs (P rows each).
            stacked: run the estimator (and context) through :func:`stacked_dense_forward`
                (inference speed; equal up to float32 round-off, no dense features kept).

        Returns:
            flow (P, 2, h, w) first -> second in pixels (context-refined at the finest level)
            and the fused features of both frames of each pair.
        """
        fused = self.fusion[level](encoder_feature, depth_feature)
        masks = None
        if self.mask_nets is not None:
            masks = self.mask_nets[level](encoder_feature, state.masks)
            state.masks = masks
            state.mask_pyramid.append(masks)
        first, second = pairing.first(fused), pairing.second(fused)
        first_masks = None if masks is None else pairing.first(masks)
        second_masks = None if masks is None else pairing.second(masks)

        warped, warped_masks = second, second_masks
        inputs = []
        if state.up_flow is not None:
            warped = warp_to_first(second, state.up_flow)
            if second_masks is not None:
                warped_masks = warp_to_first(second_masks, state.up_flow)
        cost = cost_volume(
            first,
            warped,
            first_masks,
            warped_masks,
            self.max_displacement,
            normalise=self.normalise_cost_features,
        )
        inputs = [cost, first_frame_features(first, first_masks)]
        if state.up_flow is not None:
            inputs += [state.up_flow, state.up_feat]
        estimator = self.estimators[level]
        last = level == self.num_levels - 1
        if stacked:
            size = None if last else (2 * first.shape[-2], 2 * first.shape[-1])
            context = self.context if last else None
            flow, up_flow, up_feat = stacked_dense_forward(
                estimator, torch.cat(inputs, dim=1), state.up_flow, context, size
            )
            state.up_flow, state.up_feat = up_flow, up_feat
            state.flows.append(flow)
            return LevelResult(flow=flow, first=first, second=second)
        flow, features = estimator(torch.cat(inputs, dim=1), state.up_flow)

        if last:
            flow = flow + self.context(features)
            state.up_flow = state.up_feat = None
        else:
            size = (2 * flow.shape[-2], 2 * flow.shape[-1])
            state.up_flow, state.up_feat = estimator.upsample(flow, features, size)
        state.flows.append(flow)
        return LevelResult(flow=flow, first=first, second=second)
