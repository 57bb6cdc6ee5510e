"""The typed output of every variant of the network."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class FlowDepthOutput:
    """What :class:`~flowdepth.models.net.FlowDepthNet` returns for a pair (I_t, I_t+1).

    All pyramids are FINEST FIRST.

    Attributes:
        disp_t, disp_t1: sigmoid disparities of frame t / t+1 at monodepth2 scales 0..3;
            scale s is (B, 1, H / 2^s, W / 2^s). ``disp_t1`` is empty from ``predict``; with
            F2D only ``disp_t`` is refined by the flow (``disp_t1`` is the plain decoder's).
        flow: forward flow F_t->t+1. ``flow[0]`` is (B, 2, H, W) (the finest estimate upsampled
            x4); ``flow[k]`` for k >= 1 is (B, 2, H / 2^(k+1), W / 2^(k+1)): 1/4 (context-refined),
            1/8, 1/16, 1/32, and for the PWC-Net baseline (variant I) also 1/64. Every level is in
            PIXELS OF ITS OWN RESOLUTION; channel 0 = u (along W), 1 = v.
        flow_backward: F_t+1->t in the same layout when requested, else ``None``.
        masks_t, masks_t1: dual-head masks (B, K, h, w) at 1/4, 1/8, 1/16, 1/32, or ``None``
            without dual-head.
    """

    disp_t: list[torch.Tensor]
    disp_t1: list[torch.Tensor]
    flow: list[torch.Tensor]
    flow_backward: list[torch.Tensor] | None = None
    masks_t: list[torch.Tensor] | None = None
    masks_t1: list[torch.Tensor] | None = None
