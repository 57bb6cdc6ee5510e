"""monodepth2 ``DepthDecoder`` with a per-level step API, and ``disp_to_depth``.

The decoder walks levels ``i = 4, 3, 2, 1, 0``. Each level has two halves:

- :meth:`DepthDecoder.level_feature` — ``upconv(i, 0)`` at the resolution of the incoming
  tensor (1/32 for i = 4 ... 1/2 for i = 0). Its output is the depth feature
  ``Φ_depth`` that D2F reads and F2D may replace.
- :meth:`DepthDecoder.level_output` — nearest x2 upsampling, skip concatenation,
  ``upconv(i, 1)`` and, for i in 0..3, the sigmoid disparity at scale i.

so the flow decoder can run between the two halves of each level (paper Fig. 2).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .layers import autocast_disabled_for


class Conv3x3(nn.Module):
    """Reflection-padded 3x3 convolution."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(in_channels, out_channels, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Padding only moves values. Autocast would run it in float32 (reflection padding is on
        # its float32 list): two casts of a tensor at up to full resolution.
        with autocast_disabled_for(x):
            x = self.pad(x)
        return self.conv(x)


class ConvBlock(nn.Module):
    """Reflection-padded 3x3 convolution followed by ELU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = Conv3x3(in_channels, out_channels)
        self.nonlin = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.nonlin(self.conv(x))


class DepthDecoder(nn.Module):
    """monodepth2 depth decoder: channels (16, 32, 64, 128, 256), skips, disparity at scales 0-3.

    Args:
        num_ch_enc: encoder channels at 1/2 .. 1/32.
    """

    num_ch_dec = (16, 32, 64, 128, 256)
    scales = (0, 1, 2, 3)

    def __init__(self, num_ch_enc: tuple[int, ...] = (64, 64, 128, 256, 512)):
        super().__init__()
        self.num_ch_enc = tuple(num_ch_enc)
        pre, post = [], []
        for i in range(5):
            in_pre = self.num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            pre.append(ConvBlock(in_pre, self.num_ch_dec[i]))
            in_post = self.num_ch_dec[i] + (self.num_ch_enc[i - 1] if i > 0 else 0)
            post.append(ConvBlock(in_post, self.num_ch_dec[i]))
        # Index i of these lists is monodepth2's level i (("upconv", i, 0) / ("upconv", i, 1)).
        self.upconv_pre = nn.ModuleList(pre)
        self.upconv_post = nn.ModuleList(post)
        self.dispconv = nn.ModuleList(Conv3x3(self.num_ch_dec[s], 1) for s in self.scales)
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(module.bias)

    def level_feature(self, level: int, x: torch.Tensor) -> torch.Tensor:
        """``upconv(level, 0)``.

        Args:
            x: (N, C_in, h, w): the encoder's 1/32 feature for level 4, else the previous
                level's output.

        Returns:
            Φ_depth: (N, num_ch_dec[level], h, w), same resolution as ``x``.
        """
        return self.upconv_pre[level](x)

    def level_output(
        self, level: int, depth_feature: torch.Tensor, encoder_features: list[torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Upsample ``depth_feature (N, C, h, w)``, add the skip, ``upconv(level, 1)``.

        Returns:
            x: (N, num_ch_dec[level], 2h, 2w), the input of the next level.
            disp: (N, 1, 2h, 2w) sigmoid disparity for levels 0..3, ``None`` for level 4.
        """
        x = F.interpolate(depth_feature, scale_factor=2, mode="nearest")
        if level > 0:
            x = torch.cat([x, encoder_features[level - 1]], dim=1)
        x = self.upconv_post[level](x)
        disp = torch.sigmoid(self.dispconv[level](x)) if level in self.scales else None
        return x, disp

    def forward(self, encoder_features: list[torch.Tensor]) -> list[torch.Tensor]:
        """Plain (non-interleaved) decoding.

        Args:
            encoder_features: five tensors at 1/2 .. 1/32, ``num_ch_enc`` channels.

        Returns:
            disparities at scales 0..3, finest first: scale s is (N, 1, H / 2^s, W / 2^s).
        """
        x = encoder_features[-1]
        disps: list[torch.Tensor] = []
        for level in range(4, -1, -1):
            x, disp = self.level_output(level, self.level_feature(level, x), encoder_features)
            if disp is not None:
                disps.insert(0, disp)
        return disps


def disp_to_depth(
    disp: torch.Tensor, min_depth: float = 0.1, max_depth: float = 100.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """monodepth2's conversion of the sigmoid output to depth.

    Args:
        disp: (..., ) values in [0, 1].

    Returns:
        (scaled_disp, depth), both shaped like ``disp``:
        ``scaled_disp = 1/max_depth + (1/min_depth - 1/max_depth) * disp``, ``depth = 1 / scaled_disp``.
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    scaled_disp = min_disp + (max_disp - min_disp) * disp
    return scaled_disp, 1.0 / scaled_disp
