"""Pose network (training only): a separate ResNet-18 on the 6-channel frame pair and monodepth2's
``PoseDecoder``, plus the axis-angle/translation -> 4x4 transform helpers."""

from __future__ import annotations

import torch
from torch import nn

from .encoder import ResnetEncoder, load_torchvision_resnet18
from .layers import kaiming_init

POSE_SCALE = 0.01  # monodepth2 scales the raw 6-DoF output by 0.01


class PoseDecoder(nn.Module):
    """monodepth2 PoseDecoder for one input feature and one predicted frame.

    Forward:
        feature: (B, 512, h, w) the encoder's 1/32 feature.

    Returns:
        axisangle, translation: (B, 1, 1, 3) each.
    """

    def __init__(self, encoder_channels: int = 512):
        super().__init__()
        self.squeeze = nn.Conv2d(encoder_channels, 256, 1)
        self.pose = nn.Sequential(
            nn.Conv2d(256, 256, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 256, 3, 1, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(256, 6, 1),
        )
        self.relu = nn.ReLU(inplace=True)
        kaiming_init(self, "relu")

    def forward(self, feature: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.pose(self.relu(self.squeeze(feature)))
        out = POSE_SCALE * out.mean(dim=(2, 3)).view(-1, 1, 1, 6)
        return out[..., :3], out[..., 3:]


class PoseNet(nn.Module):
    """ResNet-18 (6 input channels) + PoseDecoder.

    Forward:
        image_a, image_b: (B, 3, H, W) in [0, 1]. monodepth2 order: for a source frame after
        the target pass (target, source); for one before it pass (source, target) and use
        ``invert=True`` in :func:`transformation_from_parameters`.

    Returns:
        axisangle, translation: (B, 1, 1, 3) each.
    """

    def __init__(self, pretrained_encoder_path: str | None = None):
        super().__init__()
        self.encoder = ResnetEncoder(num_input_images=2)
        if pretrained_encoder_path is not None:  # conv1 repeated for the pair, as monodepth2
            load_torchvision_resnet18(self.encoder, pretrained_encoder_path)
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1])

    def forward(
        self, image_a: torch.Tensor, image_b: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.encoder(torch.cat([image_a, image_b], dim=1))
        return self.decoder(features[-1])


def _as_vectors(x: torch.Tensor, name: str) -> torch.Tensor:
    if x.shape[-1] != 3 or x.numel() % 3:
        raise ValueError(f"{name} must end in a dimension of 3, got {tuple(x.shape)}")
    return x.reshape(-1, 3)


def rot_from_axisangle(axisangle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula.

    Args:
        axisangle: (B, 3), (B, 1, 3) or (B, 1, 1, 3); direction = axis, norm = angle (radians).

    Returns:
        (B, 4, 4) homogeneous rotation matrices.
    """
    vec = _as_vectors(axisangle, "axisangle")
    angle = vec.norm(dim=1, keepdim=True)
    axis = vec / (angle + 1e-7)
    cos, sin = torch.cos(angle), torch.sin(angle)
    one_minus_cos = 1.0 - cos
    x, y, z = axis[:, 0:1], axis[:, 1:2], axis[:, 2:3]
    rows = [
        [
            x * x * one_minus_cos + cos,
            x * y * one_minus_cos - z * sin,
            x * z * one_minus_cos + y * sin,
        ],
        [
            x * y * one_minus_cos + z * sin,
            y * y * one_minus_cos + cos,
            y * z * one_minus_cos - x * sin,
        ],
        [
            x * z * one_minus_cos - y * sin,
            y * z * one_minus_cos + x * sin,
            z * z * one_minus_cos + cos,
        ],
    ]
    rot = vec.new_zeros(vec.shape[0], 4, 4)
    for i in range(3):
        for j in range(3):
            rot[:, i, j] = rows[i][j][:, 0]
    rot[:, 3, 3] = 1.0
    return rot


def translation_matrix(translation: torch.Tensor) -> torch.Tensor:
    """(B, 3)-like translation -> (B, 4, 4) homogeneous translation matrices."""
    t = _as_vectors(translation, "translation")
    matrix = torch.eye(4, dtype=t.dtype, device=t.device).repeat(t.shape[0], 1, 1)
    matrix[:, :3, 3] = t
    return matrix


def transformation_from_parameters(
    axisangle: torch.Tensor, translation: torch.Tensor, invert: bool = False
) -> torch.Tensor:
    """Pose-net output -> 4x4 camera transform (monodepth2).

    Args:
        axisangle, translation: (B, 3), (B, 1, 3) or (B, 1, 1, 3).
        invert: return the inverse transform ``R^T (x - t)``.

    Returns:
        (B, 4, 4): ``T(t) @ R`` or, with ``invert``, ``R^T @ T(-t)``.
    """
    rot = rot_from_axisangle(axisangle)
    t = _as_vectors(translation, "translation")
    if invert:
        rot = rot.transpose(1, 2)
        t = -t
    trans = translation_matrix(t)
    return rot @ trans if invert else trans @ rot
